"""Training loop: every preset end to end, resume equivalence, Ctrl-C, bad input."""

from __future__ import annotations

import json
import signal

import gymnasium as gym
import numpy as np
import pytest

from qcsane import QCSANE
from qcsane.config import PRESETS
from qcsane.files import read_csv
from qcsane.train import Trainer, TrainingError


def comparable(rows):
    return [{k: v for k, v in r.items() if k not in ("time_s", "fps")} for r in rows]


@pytest.mark.parametrize("preset", [p if p == "sac" else pytest.param(p, marks=pytest.mark.slow) for p in PRESETS])
def test_every_preset_trains_and_writes_a_run_directory(tmp_path, tiny_agent, preset) -> None:
    agent = tiny_agent(preset, epochs=2)
    agent.learn(run_dir=tmp_path / "run")
    run = tmp_path / "run"
    for name in ("config.json", "metrics.csv", "model_last.pt", "model_best.pt", "checkpoint.json"):
        assert (run / name).exists(), name
    assert any((run / "tensorboard").iterdir())
    rows = read_csv(run / "metrics.csv")
    assert [int(r["step"]) for r in rows] == [150, 300]
    n = agent.config.n_agents
    for key in ["eval_return_selected", "selected_agent", "loss_q", "loss_pi", "q", "logp", "fps"] + [
        f"eval_return_agent{i}" for i in range(n)
    ]:
        assert rows[-1][key] != "", key
    if agent.config.actor == "spiking":
        assert 0.0 <= float(rows[-1]["firing_rate_layer0"]) <= 1.0
    info = json.loads((run / "config.json").read_text())
    assert info["config"]["n_agents"] == n and info["env"]["env_id"] == "InvertedPendulum-v5" and info["qcsane_version"]
    assert info["runtime"] == {
        "device": "cpu",
        "backend": "stacked",
        "precision": "fp32",
        "threads": None,
        "acting": "numpy",
        "portable": False,
    }
    # the selected agent is the arg-max of the logged test returns
    returns = [float(rows[-1][f"eval_return_agent{i}"]) for i in range(n)]
    assert int(rows[-1]["selected_agent"]) == int(np.argmax(returns))


@pytest.mark.slow
def test_resumed_run_equals_uninterrupted_run(tmp_path, tiny_agent) -> None:
    full = Trainer(tiny_agent(epochs=3, seed=4), run_dir=tmp_path / "full", tensorboard=False)
    full.run()
    part = Trainer(tiny_agent(epochs=3, seed=4), run_dir=tmp_path / "part", tensorboard=False)
    part.run(callback=lambda row: row["epoch"] < 0)  # stop after the first epoch
    assert len(part.rows) == 1
    resumed = Trainer(tiny_agent(epochs=3, seed=4), run_dir=tmp_path / "part", resume=True, tensorboard=False)
    resumed.run()
    assert comparable(resumed.rows) == comparable(full.rows)
    assert comparable(read_csv(tmp_path / "part" / "metrics.csv")) == comparable(
        read_csv(tmp_path / "full" / "metrics.csv")
    )


class InterruptAt(gym.Wrapper):
    """Delivers a real signal (SIGINT as Ctrl-C would, SIGTERM as kill or a scheduler would) during the k-th step."""

    def __init__(self, env, k, signum=signal.SIGINT):
        super().__init__(env)
        self.k, self.count, self.signum = k, 0, signum

    def step(self, action):
        self.count += 1
        if self.count == self.k:
            signal.raise_signal(self.signum)
        return self.env.step(action)


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_mid_epoch_saves_and_resume_continues_identically(tmp_path, tiny_agent, signum) -> None:
    full = Trainer(tiny_agent(epochs=2, seed=1), run_dir=tmp_path / "full", tensorboard=False)
    full.run()
    trainer = Trainer(tiny_agent(epochs=2, seed=1), run_dir=tmp_path / "cut", tensorboard=False)
    trainer.env = InterruptAt(trainer.env, 237, signum)  # mid-epoch, mid-episode, after some update rounds
    trainer.run()
    assert trainer.t == 237 and json.loads((tmp_path / "cut" / "checkpoint.json").read_text())["step"] == 237
    assert trainer.stop_signal == signum and signal.getsignal(signum) is not trainer._request_stop  # restored
    resumed = Trainer(tiny_agent(epochs=2, seed=1), run_dir=tmp_path / "cut", resume=True, tensorboard=False)
    resumed.run()
    assert comparable(resumed.rows) == comparable(full.rows)
    a, b = QCSANE.load(tmp_path / "full" / "model_last.pt"), QCSANE.load(tmp_path / "cut" / "model_last.pt")
    obs = np.random.default_rng(0).standard_normal((5, 4))
    np.testing.assert_array_equal(a.predict(obs, deterministic=True)[0], b.predict(obs, deterministic=True)[0])


def test_existing_run_directory_is_refused(tmp_path, tiny_agent) -> None:
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "metrics.csv").write_text("x")
    with pytest.raises(TrainingError, match=r"exists; continue it \(resume=True\) or replace it \(overwrite=True\)"):
        Trainer(tiny_agent(), run_dir=tmp_path / "run")
    with pytest.raises(TrainingError, match="not a run directory; refusing to delete it"):
        Trainer(tiny_agent(), run_dir=tmp_path / "run", overwrite=True)
    (tmp_path / "run" / "config.json").write_text("{}")
    Trainer(tiny_agent(), run_dir=tmp_path / "run", overwrite=True)
    assert not (tmp_path / "run" / "metrics.csv").exists()


@pytest.mark.slow
def test_resume_without_checkpoint_or_with_corrupt_one_is_refused(tmp_path, tiny_agent) -> None:
    with pytest.raises(TrainingError, match="no checkpoint"):
        Trainer(tiny_agent(), run_dir=tmp_path / "empty", resume=True)
    t = Trainer(tiny_agent(epochs=1), run_dir=tmp_path / "run", tensorboard=False)
    t.run()
    folder = tmp_path / "run" / json.loads((tmp_path / "run" / "checkpoint.json").read_text())["folder"]
    (folder / "state.pt").write_bytes(b"garbage")
    with pytest.raises(TrainingError, match="checkpoint unreadable"):
        Trainer(tiny_agent(epochs=1), run_dir=tmp_path / "run", resume=True)


class NaNAt(gym.Wrapper):
    def __init__(self, env, k):
        super().__init__(env)
        self.k, self.count = k, 0

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.count += 1
        if self.count == self.k:
            obs = obs * np.nan
        return obs, r, term, trunc, info


def test_nan_observation_is_refused_with_the_step_number(tiny_agent) -> None:
    trainer = Trainer(tiny_agent(), tensorboard=False)
    trainer.env = NaNAt(trainer.env, 42)
    with pytest.raises(TrainingError, match="at step 41"):
        trainer.run()
    assert len(trainer.buffer) == 41  # nothing poisoned the buffer


@pytest.mark.slow
def test_classic_control_env_with_wider_action_bounds_trains(tmp_path, tiny_agent) -> None:
    """Pendulum-v1: Box spaces, actions in [-2, 2] (act_limit 2), truncation only."""
    agent = tiny_agent("popsan", env="Pendulum-v1", epochs=1, max_ep_len=100)
    assert agent.actor.act_limit == 2.0
    agent.learn(run_dir=tmp_path / "p")
    acts, _ = agent.predict(np.zeros((16, 3)))
    assert acts.shape == (16, 1) and np.all(np.abs(acts) <= 2.0)
    assert len(read_csv(tmp_path / "p" / "metrics.csv")) == 1


class AlternatingEnds(gym.Wrapper):
    """Even episodes end in a terminal at their 5th step, odd ones are truncated at their 8th."""

    def __init__(self, env):
        super().__init__(env)
        self.episode, self.k = -1, 0

    def reset(self, **kw):
        self.episode, self.k = self.episode + 1, 0
        return self.env.reset(**kw)

    def step(self, action):
        obs, r, _, _, info = self.env.step(action)
        self.k += 1
        even = self.episode % 2 == 0
        return obs, r, even and self.k == 5, not even and self.k == 8, info


def test_terminal_steps_store_done_and_truncations_do_not(tiny_agent) -> None:
    """The stored flag d is the terminal alone: a time-limit truncation bootstraps (d = 0)."""
    env = AlternatingEnds(gym.make("Pendulum-v1"))
    agent = tiny_agent("popsan", env=env, max_ep_len=1000, update_after=10_000, steps_per_epoch=60, epochs=1)
    trainer = Trainer(agent, agent.env_source, tensorboard=False)
    ends: list[tuple[bool, bool]] = []
    real_step = trainer.env.step

    def step(action):
        out = real_step(action)
        ends.append((bool(out[2]), bool(out[3])))
        return out

    trainer.env.step = step  # type: ignore[method-assign]
    trainer.run(total_steps=60)
    terminal = np.array([t for t, _ in ends])
    truncated = np.array([u for _, u in ends])
    assert terminal.any() and truncated.any() and not (terminal & truncated).any()
    np.testing.assert_array_equal(trainer.buffer.done[:60], terminal.astype(np.float32))


@pytest.mark.slow
def test_snapshots_keep_every_epochs_model(tmp_path, tiny_agent) -> None:
    agent = tiny_agent(epochs=2)
    Trainer(agent, run_dir=tmp_path / "run", tensorboard=False, snapshots=True).run()
    names = sorted(p.name for p in (tmp_path / "run" / "models").iterdir())
    assert names == ["model_000000150.pt", "model_000000300.pt"]
    last = QCSANE.load(tmp_path / "run" / "models" / names[-1])
    obs = np.random.default_rng(0).standard_normal((3, 4))
    np.testing.assert_array_equal(last.predict(obs, deterministic=True)[0], agent.predict(obs, deterministic=True)[0])


def test_the_progress_says_when_the_update_compiles_and_leaves_it_out_of_the_time_left(tiny_agent, capsys) -> None:
    """A first epoch that compiles for minutes must not read as a stall or as a five-hour run (issue: first hour)."""
    agent = tiny_agent("sac", epochs=2)
    agent.runtime = agent.runtime.replace(backend="compiled-update")  # announced as compiling; runs eagerly here
    agent.learn(progress_bar=True)
    out = capsys.readouterr().out
    assert out.count("compiling the update (torch.compile of the whole update;") == 1
    assert "compiled the update in" in out and "left out of the time-left estimate" in out
    assert "random warm-up: the time left is known after it" in out and "(100%)" in out
    last = [line for line in out.splitlines() if line.startswith("train: step 300/300")]
    assert last and last[0].endswith(", done")  # no "time left known after it" at 100%
    agent.learn(150, progress_bar=True)  # the same process: compiled already, nothing to announce
    assert "compiling the update" not in capsys.readouterr().out


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if hasattr(a, "shape"):
        return np.array_equal(np.asarray(a), np.asarray(b))
    return a == b or (isinstance(a, float) and np.isnan(a) and np.isnan(b))


def test_every_field_of_the_trainer_state_is_resumed(tiny_agent, tmp_path, monkeypatch) -> None:
    """Trainer state is data: each field of TrainerState, taken mid-epoch (running episode, the epoch's sums),
    comes back from the checkpoint as it was. A field that a save or a load forgot fails here by name."""
    import threading
    from dataclasses import fields

    from qcsane.train.state import TrainerState

    agent = tiny_agent("sac", epochs=2)
    event = threading.Event()
    trainer = Trainer(agent, run_dir=tmp_path / "run", tensorboard=False, stop=event)
    real = trainer.logger.advance

    def advance(step: int) -> None:  # stop in the middle of the second epoch, a training episode running
        real(step)
        if step == 213:
            event.set()

    monkeypatch.setattr(trainer.logger, "advance", advance)
    trainer.run()
    assert trainer.t == 213 and trainer.state.sums and trainer.state.episode_actions  # mid-epoch, mid-episode
    saved = trainer.state
    resumed = Trainer(tiny_agent("sac", epochs=2), run_dir=tmp_path / "run", resume=True, tensorboard=False)
    names = [f.name for f in fields(TrainerState)]
    assert {"t", "episode", "episode_actions", "obs", "rows", "sums", "rng", "best_return"} <= set(names)
    for name in names:
        assert _same(getattr(saved, name), getattr(resumed.state, name)), name


def test_a_checkpoint_from_before_the_state_record_still_resumes() -> None:
    """Format 1 (the trainer's attributes by name): what the HalfCheetah study's first checkpoints hold."""
    from qcsane.train.state import TrainerState

    old = {"format": 1, "t": 300, "episode": 2, "episode_actions": np.zeros((5, 3), np.float32), "ep_ret": 1.5}
    old |= {"ep_len": 5, "obs": np.ones(4), "rows": [{"step": 300}], "epoch_sums": {"loss_q": 2.0}}
    old |= {"epoch_updates": 50, "epoch_train_returns": [3.0], "best_return": 7.0, "elapsed": 9.0, "rng": {"x": 1}}
    state = TrainerState.from_dict(old)
    assert (state.t, state.sums, state.n_updates, state.train_returns, state.rng) == (
        300,
        {"loss_q": 2.0},
        50,
        [3.0],
        {"x": 1},
    )
    assert len(state.episode_actions) == 5 and state.best_return == 7.0


def test_the_line_at_the_end_of_the_warm_up_gives_no_time_left_from_its_rate(capsys, monkeypatch) -> None:
    """The quickstart printed "5591 steps/s, about 0.0 min left" at step 1000: the warm-up's rate, not the run's."""
    from qcsane.train.logger import RunLogger

    monkeypatch.setattr("sys.stdout.isatty", lambda: False)
    logger = RunLogger(None, progress=True, tensorboard=False)
    logger.start(total=10_000, step=0, warmup=1_000)
    for step in (500, 1_000, 1_500):
        logger.advance(step)
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(", ")[-1] for line in lines[:2]] == ["random warm-up: the time left is known after it"] * 2
    assert lines[2].startswith("train: step 1500/10000") and "min left" in lines[2]
