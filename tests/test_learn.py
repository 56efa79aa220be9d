"""learn() as Stable-Baselines3's: one meaning of the step budget, exact continuation for any N, SB3's
reset_num_timesteps and callbacks, and a process whose global random streams are its own."""

from __future__ import annotations

import csv
import inspect
import random

import numpy as np
import pytest
import torch

from qcsane import QCSANE
from qcsane.errors import TrainingError


def _rows(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("time_s", "fps")} for r in rows]


def _csv(path) -> list[dict]:
    with open(path, newline="") as fh:
        return _rows(list(csv.DictReader(fh)))


def _same_weights(a: QCSANE, b: QCSANE) -> None:
    for part in ("actor", "critic"):
        sa, sb = a.model_state()[part], b.model_state()[part]
        assert sa.keys() == sb.keys()
        for key in sa:
            assert torch.equal(sa[key], sb[key]), f"{part}.{key}"


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["qc-sane", "sac"])
def test_learn_150_250_600_is_learn_1000_inside_one_epoch(tiny_agent, tmp_path, preset) -> None:
    """Issue 47's check: the pieces stop mid-epoch and mid-episode; the next one continues from that step."""
    epoch = dict(steps_per_epoch=1000, epochs=1, update_every=50)  # 900 updates, in rounds of 50
    pieces, whole = tiny_agent(preset, **epoch), tiny_agent(preset, **epoch)
    seen: list[dict] = []
    pieces.learn(150, callback=seen.append, run_dir=tmp_path / "pieces")
    for n in (250, 600):
        torch.manual_seed(n)  # what the process does between the calls is not the run's
        np.random.default_rng(n).normal(size=3)
        assert seen == [] and pieces.num_timesteps in (150, 400)
        pieces.learn(n, callback=seen.append, reset_num_timesteps=False)
    whole.learn(1000, run_dir=tmp_path / "whole")
    assert pieces.num_timesteps == whole.num_timesteps == 1000 and [r["step"] for r in seen] == [1000]
    assert pieces.trainer is not None and whole.trainer is not None
    assert pieces.trainer.state.episode == whole.trainer.state.episode > 4  # episodes of at most 200 steps
    assert _rows(pieces.trainer.rows) == _rows(whole.trainer.rows)
    assert _csv(tmp_path / "pieces" / "metrics.csv") == _csv(tmp_path / "whole" / "metrics.csv")
    _same_weights(pieces, whole)
    assert pieces.trainer.buffer.size == whole.trainer.buffer.size == 1000


@pytest.mark.slow
def test_a_keyword_that_changes_nothing_of_training_continues_the_run_and_one_that_would_is_refused(
    tiny_agent, tmp_path
) -> None:
    agent = tiny_agent("sac")
    agent.learn(150, run_dir=tmp_path / "run")
    agent.learn(150, reset_num_timesteps=False, tensorboard=False, snapshots=True, progress_bar=False)
    assert agent.num_timesteps == 300 and [r["step"] for r in agent.trainer.rows] == [150, 300]  # type: ignore[union-attr]
    assert agent.trainer.buffer.size == 300  # type: ignore[union-attr]
    assert (tmp_path / "run" / "models" / "model_000000300.pt").exists()  # snapshots from this call on
    for given, name in (({"overwrite": True}, "overwrite"), ({"run_dir": tmp_path / "b"}, "run_dir")):
        with pytest.raises(TrainingError, match=rf"step 300\); {name} would start another"):
            agent.learn(150, reset_num_timesteps=False, **given)
    with pytest.raises(TrainingError, match="holds the previous one"):  # SB3's default starts a new run
        agent.learn(150, run_dir=tmp_path / "run")
    assert agent.num_timesteps == 300  # nothing of it trained


def test_learn_has_sb3s_parameter_names_and_reset_default() -> None:
    from stable_baselines3 import SAC

    ours, theirs = inspect.signature(QCSANE.learn).parameters, inspect.signature(SAC.learn).parameters
    for name in ("total_timesteps", "callback", "reset_num_timesteps", "progress_bar"):
        assert name in ours
        if name != "total_timesteps":  # SB3 requires it; here it defaults to the config's budget
            assert ours[name].default == theirs[name].default, name
    assert list(ours)[1:3] == list(theirs)[1:3]  # (self,) total_timesteps, callback: positional as in SB3


@pytest.mark.slow
def test_reset_num_timesteps_does_to_the_counter_the_buffer_and_the_logs_what_it_does_in_sb3(tiny_agent, tmp_path):
    """Side by side on Pendulum-v1: the same three calls, the same counters and buffer sizes; logs continue on
    False and start a new record on True (SB3: a new TensorBoard folder; here: a new run, in a new run_dir)."""
    from stable_baselines3 import SAC

    sb3 = SAC("MlpPolicy", "Pendulum-v1", learning_starts=50, batch_size=16, policy_kwargs={"net_arch": [8]}, seed=0)
    sb3.tensorboard_log = str(tmp_path / "sb3")
    ours = tiny_agent("sac", env="Pendulum-v1", start_steps=50, update_after=50)
    seen = []
    for model in (sb3, ours):
        model.learn(250)  # one 200-step episode ends
        first = model.num_timesteps
        model.learn(60, reset_num_timesteps=False)
        continued = model.num_timesteps
        if model is sb3:
            model.learn(60)
        else:
            model.learn(60, run_dir=tmp_path / "second")
        size = sb3.replay_buffer.size() if model is sb3 else ours.trainer.buffer.size  # type: ignore[union-attr]
        episodes = sb3._episode_num if model is sb3 else ours.trainer.state.episode  # type: ignore[union-attr]
        seen.append((first, continued, model.num_timesteps, size, episodes))
    assert seen[0] == seen[1] == (250, 310, 60, 370, 0)  # the reset run's episode counter starts again
    assert sorted(p.name for p in (tmp_path / "sb3").iterdir()) == ["SAC_1", "SAC_2"]  # False: SAC_1 goes on
    assert [r["step"] for r in ours.trainer.rows] == []  # type: ignore[union-attr]  # a new run: 60 < one epoch
    assert (tmp_path / "second" / "checkpoint.json").exists()  # stopped inside its first epoch, continuable


@pytest.mark.slow
def test_an_sb3_callback_is_called_every_step_and_stops_training(tiny_agent, tmp_path) -> None:
    from stable_baselines3.common.callbacks import BaseCallback

    class StopAt(BaseCallback):
        def __init__(self, step: int) -> None:
            super().__init__()
            self.step, self.rewards, self.ends, self.ended = step, 0.0, 0, False

        def _on_step(self) -> bool:
            assert self.locals["new_obs"].shape == (1, 4) and self.locals["dones"].shape == (1,)
            self.rewards += float(self.locals["rewards"][0])
            self.ends += int(self.locals["dones"][0])
            return self.num_timesteps < self.step

        def _on_training_end(self) -> None:
            self.ended = True

    agent, stop, count = tiny_agent("sac"), StopAt(120), StopAt(10**9)
    agent.learn(300, callback=[stop, count], run_dir=tmp_path / "run")
    assert agent.num_timesteps == 120 and stop.n_calls == count.n_calls == 120 and stop.ended
    assert stop.model is agent and stop.training_env is agent.trainer.env  # type: ignore[union-attr]
    assert stop.ends > 0 and stop.rewards == 120 - stop.ends  # InvertedPendulum-v5: 1 a step, 0 for the fall
    assert (tmp_path / "run" / "checkpoint.json").exists() and (tmp_path / "run" / "model_last.pt").exists()
    with pytest.raises(TypeError, match="takes a function of each epoch's metrics row or SB3 BaseCallbacks"):
        agent.learn(10, callback=3, reset_num_timesteps=False)


def test_training_leaves_the_process_global_random_streams_alone_unless_asked(tiny_agent) -> None:
    np.random.seed(7)
    random.seed(7)
    before = (np.random.get_state()[1].copy(), random.getstate())
    tiny_agent("sac", epochs=1, steps_per_epoch=40, start_steps=20, update_after=20).learn()
    assert np.array_equal(np.random.get_state()[1], before[0]) and random.getstate() == before[1]
    asked = tiny_agent("sac", epochs=1, steps_per_epoch=40, start_steps=20, update_after=20, seed=3)
    asked.learn(seed_globals=True)  # seeded with the config's seed (3), and nothing of the run draws from it
    after = np.random.get_state()[1].copy()
    np.random.seed(3)
    assert np.array_equal(after, np.random.get_state()[1]) and not np.array_equal(after, before[0])


@pytest.mark.slow
def test_a_run_tested_inside_an_epoch_by_an_older_qcsane_is_not_continued(tiny_agent, tmp_path) -> None:
    agent = tiny_agent("sac", epochs=2, steps_per_epoch=100)
    trainer = agent.run(250, tmp_path / "run", tensorboard=False)
    assert [r["step"] for r in trainer.rows] == [100, 200]  # no test where the budget ended
    assert (tmp_path / "run" / "checkpoint.json").exists()
    trainer.state.rows.append({**trainer.rows[-1], "step": 250})  # what an older qcsane recorded there
    with pytest.raises(TrainingError, match="tested at step 250, inside an epoch"):
        trainer.run(300)
