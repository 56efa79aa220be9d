"""Robustness grid, sensor-noise wrapper, sensitivity and comparison studies."""

from __future__ import annotations

import hashlib
import json

import gymnasium as gym
import numpy as np
import pytest

from qcsane import QCSANE, Config
from qcsane.cli import main
from qcsane.envs import space_spec
from qcsane.evaluation import run_episodes, run_episodes_sequential
from qcsane.files import read_csv
from qcsane.studies.paper import robustness as rb
from qcsane.studies.paper import robustness_run as rrun

ENV = "InvertedPendulum-v5"
SMALL = dict(hidden_sizes=(16, 16), steps_per_epoch=120, epochs=1, start_steps=60, update_after=60, update_every=30)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, tiny, cpu):
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for name, kw in {"q3": {}, "q2": {"quantiles": (0.1, 0.9)}, "n2": {"n_agents": 2}}.items():
        fields = tiny(**SMALL, batch_size=16, replay_size=500, max_ep_len=60, **kw)
        agent = QCSANE(ENV, Config.preset("qc-sane", **fields), cpu)
        agent.learn(run_dir=root / name, tensorboard=False)
        out[name] = root / name
    return out


def test_batched_grid_equals_sequential_cells_and_sigma_zero_is_clean(runs) -> None:
    agent = QCSANE.load(runs["q3"] / "model_best.pt")
    cells = [rb.Cell(d, s, seed, e) for d, s in [(0, 1.0), (2, 0.4), (3, 0.0)] for seed in range(2) for e in range(2)]
    clean = [rb.Cell(rb.CLEAN, 0.0, seed, e) for seed in range(2) for e in range(2)]
    for space in ("raw", "normalized"):
        episodes = [rb.cell_episode(c, agent.selected, space) for c in cells + clean]
        batched, _ = run_episodes(agent, ENV, episodes, agent.config.max_ep_len)
        sequential, _ = run_episodes_sequential(agent, ENV, episodes, agent.config.max_ep_len)
        np.testing.assert_array_equal(batched, sequential)
        np.testing.assert_array_equal(batched[8:12], batched[12:16])  # sigma = 0 reproduces the clean episodes
    assert not np.array_equal(batched[0:4], batched[12:16])  # noise does change the outcome


@pytest.mark.slow
def test_parallel_workers_give_the_same_returns(runs) -> None:
    agent = QCSANE.load(runs["q3"] / "model_best.pt")
    episodes = [rb.cell_episode(c, agent.selected, "raw") for c in rb.grid_cells([0, 1], [0.5], 2, 2)]
    single, _ = rrun.run_grid(runs["q3"] / "model_best.pt", episodes, workers=1)
    multi, _ = rrun.run_grid(runs["q3"] / "model_best.pt", episodes, workers=2, chunks_per_worker=2)
    np.testing.assert_array_equal(single, multi)


def test_robustness_command_writes_every_output(runs, tmp_path, capsys) -> None:
    argv = [
        "robustness",
        str(runs["q3"]),
        "--seeds",
        "2",
        "--episodes",
        "1",
        "--sigmas",
        "0.5",
        "0.1",
        "--dims",
        "0,3",
        "--out",
        str(tmp_path),
        "--no-progress",
        "--workers",
        "1",
    ]
    assert main(argv) == 0
    for name in ("robustness.csv", "robustness_summary.csv", "robustness_heatmap.png", "robustness_table.md"):
        assert (tmp_path / name).stat().st_size > 0, name
    rows = read_csv(tmp_path / "robustness.csv")
    assert len(rows) == 2 + 2 * 2 * 2 and {"dim", "sigma", "seed", "episode", "return", "length"} <= set(rows[0])
    table = (tmp_path / "robustness_table.md").read_text()
    assert "| clean |" in table and "| 3 |" in table and "sigma=0.5" in table
    # a rerun gives the same numbers
    assert main(argv) == 0
    assert read_csv(tmp_path / "robustness.csv") == rows


@pytest.mark.parametrize(
    "extra, message",
    [(["--dims", "0,9"], "unknown observation dimension"), (["--sigmas", "0.5", "-1"], "sigmas must be >= 0")],
)
def test_robustness_bad_input(runs, capsys, extra, message) -> None:
    assert main(["robustness", str(runs["q3"]), "--no-progress", *extra]) == 2
    assert message in capsys.readouterr().err


def test_run_without_model_is_refused(tmp_path, capsys) -> None:
    (tmp_path / "config.json").write_text("{}")
    assert main(["robustness", str(tmp_path)]) == 2
    assert "has no model_best.pt" in capsys.readouterr().err


def test_sensor_noise_wrapper() -> None:
    base = gym.make(ENV)
    clean, _ = base.reset(seed=3)
    env = rb.SensorNoise(gym.make(ENV), dim=1, sigma=0.5, seed=0)
    noisy, _ = env.reset(seed=3)
    assert noisy[0] == clean[0] and noisy[2:].tolist() == clean[2:].tolist() and noisy[1] != clean[1]
    again, _ = rb.SensorNoise(gym.make(ENV), dim=1, sigma=0.5, seed=0).reset(seed=3)
    assert again.tolist() == noisy.tolist()
    with pytest.raises(ValueError, match="dim must be in"):
        rb.SensorNoise(gym.make(ENV), dim=4, sigma=0.1)
    with pytest.raises(ValueError, match="sigma must be >= 0"):
        rb.SensorNoise(gym.make(ENV), dim=0, sigma=-0.1)


def test_sensor_noise_is_rebuilt_from_the_env_spec() -> None:
    env = rb.SensorNoise(gym.make(ENV), dim=2, sigma=0.3, seed=5)
    again = gym.make(env.spec)
    assert isinstance(again, rb.SensorNoise) and (again.noise.dim, again.noise.sigma) == (2, 0.3)
    a, b = env.reset(seed=11)[0], again.reset(seed=11)[0]
    assert a.tolist() == b.tolist() and a[2] != gym.make(ENV).reset(seed=11)[0][2]


@pytest.mark.slow
def test_robustness_grid_is_incremental(runs, tmp_path, monkeypatch) -> None:
    """An interrupted grid keeps its finished chunks; the rerun runs only the rest, same results."""
    params = rb.grid_params(sigmas=(0.5, 0.2), seeds=2, episodes=3, dims="0,1")
    whole = rrun.run_robustness(runs["q3"], params, out=tmp_path / "whole", workers=1, show_progress=False)
    real_run_episodes = rrun.run_episodes
    calls: list[int] = []
    cut = [True]

    def interrupted(agent, env, episodes, max_ep_len, envs=None):
        calls.append(len(episodes))
        if cut[0] and len(calls) == 2:
            cut[0] = False
            raise KeyboardInterrupt
        return real_run_episodes(agent, env, episodes, max_ep_len, envs)

    monkeypatch.setattr(rrun, "CHUNK_EPISODES", 10)
    monkeypatch.setattr(rrun, "run_episodes", interrupted)
    with pytest.raises(KeyboardInterrupt):
        rrun.run_robustness(runs["q3"], params, out=tmp_path / "cut", workers=1, show_progress=False)
    partial = (tmp_path / "cut" / rrun.PARTIAL).read_text().splitlines()
    assert len(partial) == 1 + calls[0] and not (tmp_path / "cut" / "robustness.json").exists()
    calls.clear()
    again = rrun.run_robustness(runs["q3"], params, out=tmp_path / "cut", workers=1, show_progress=False)
    assert sum(calls) == whole["meta"]["episodes"] - (len(partial) - 1)  # only the missing episodes
    assert again["summary"] == whole["summary"] and not (tmp_path / "cut" / rrun.PARTIAL).exists()
    assert read_csv(tmp_path / "cut" / "robustness.csv") == read_csv(tmp_path / "whole" / "robustness.csv")


@pytest.mark.slow
def test_sensitivity_and_compare(runs, tmp_path, capsys) -> None:
    grid = ["--seeds", "1", "--episodes", "1", "--sigmas", "0.5", "--dims", "0,1", "--workers", "1"]
    assert main(["sensitivity", str(runs["q3"]), str(runs["q2"]), "--out", str(tmp_path / "s"), *grid]) == 0
    assert "sensitivity to quantiles" in capsys.readouterr().out
    for name in ("sensitivity.md", "sensitivity.tex", "sensitivity.csv", "sensitivity_std_heatmap.png"):
        assert (tmp_path / "s" / name).exists()
    assert "\\begin{tabular}" in (tmp_path / "s" / "sensitivity.tex").read_text()
    # the grids went into the study's folder, not into the runs (a run's own grid is never replaced)
    assert not (runs["q3"] / "robustness.json").exists()
    assert json.loads((tmp_path / "s" / "grids" / f"0_{runs['q3'].name}" / "robustness.json").read_text())
    # three runs differing in two fields are refused, naming the difference
    assert (
        main(["sensitivity", str(runs["q3"]), str(runs["q2"]), str(runs["n2"]), "--out", str(tmp_path / "x"), *grid])
        == 2
    )
    err = capsys.readouterr().err
    assert "differ in" in err and "n_agents" in err and "quantiles" in err
    # a run's own grid of other settings: compare leaves every file of the run as it was (md5)
    own = ["--seeds", "1", "--episodes", "1", "--sigmas", "0.2", "--dims", "0", "--workers", "1", "--no-progress"]
    assert main(["robustness", str(runs["q3"]), *own]) == 0
    md5 = {p.name: hashlib.md5(p.read_bytes()).hexdigest() for p in runs["q3"].glob("robustness*")}
    assert main(["compare", str(runs["q3"]), str(runs["n2"]), "--out", str(tmp_path / "c"), *grid]) == 0
    table = (tmp_path / "c" / "compare_table.md").read_text()
    assert "keeps most" in table and "| 0 |" in table
    assert (tmp_path / "c" / "compare_heatmap.png").exists()
    assert {p.name: hashlib.md5(p.read_bytes()).hexdigest() for p in runs["q3"].glob("robustness*")} == md5
    # with the run's own settings, its grid is reused (same model, by SHA-256): nothing computed for it
    same = ["--seeds", "1", "--episodes", "1", "--sigmas", "0.2", "--dims", "0", "--workers", "1"]
    assert main(["compare", str(runs["q3"]), str(runs["n2"]), "--out", str(tmp_path / "d"), *same]) == 0
    assert not (tmp_path / "d" / "grids" / f"0_{runs['q3'].name}").exists()


def test_compare_keeps_most_is_the_share_of_the_clean_return(tmp_path) -> None:
    """A run with a high return under noise but a much higher clean one keeps less: the share decides."""
    from qcsane.files import file_sha256, write_csv
    from qcsane.model import Model
    from qcsane.studies.paper.compare import compare

    params = rb.grid_params(sigmas=(0.5,), seeds=1, episodes=1, dims="0")
    model = Model(space_spec(gym.make("Hopper-v5"), "Hopper-v5"), Config(hidden_sizes=(8,), n_agents=1))
    for name, clean, noisy in (("small", 100.0, 90.0), ("big", 1000.0, 500.0)):
        run = tmp_path / name
        run.mkdir()
        info = {"config": Config().to_dict(), "env": {"env_id": "Hopper-v5"}}
        (run / "config.json").write_text(json.dumps(info))
        model.save(run / "model_best.pt")
        rows = [{"agent": 0, "dim": -1, "sigma": 0.0, "mean": clean, "std": 0.0, "n": 1}]
        rows.append({"agent": 0, "dim": 0, "sigma": 0.5, "mean": noisy, "std": 0.0, "n": 1})
        write_csv(run / "robustness_summary.csv", rows)
        meta = {"params": params, "selected": 0, "model_sha256": file_sha256(run / "model_best.pt")}
        (run / "robustness.json").write_text(json.dumps(meta))
    compare([tmp_path / "small", tmp_path / "big"], tmp_path, params)
    table = (tmp_path / "compare_table.md").read_text()
    assert "| clean | 100.0 | 1000.0 | — |" in table
    assert "| 0 | 90.0 (90%) | 500.0 (50%) | small |" in table
    assert rb.kept([90.0], [100.0]) == pytest.approx(0.9) and np.isnan(rb.kept([1.0], [-5.0]))


def test_dims_are_given_as_sigmas_are_or_as_one_comma_list() -> None:
    from qcsane.cli import build_parser
    from qcsane.cli.studies import params_from_args

    parser = build_parser()
    for given in (["0", "3"], ["0,3"]):
        args = parser.parse_args(["robustness", "runs/x", "--dims", *given])
        assert params_from_args(args)["dims"] == "0,3"
    assert params_from_args(parser.parse_args(["robustness", "runs/x"]))["dims"] == "all"
