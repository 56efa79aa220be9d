"""Sweeps: spec parsing and refusal, trial names, skip / retry / resume, locks, the paper's specs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from qcsane.cli import main
from qcsane.files import read_csv
from qcsane.rundir.lock import lock_state
from qcsane.sweep import load_spec, parse_spec, run_sweep
from qcsane.sweep import trial as trial_mod
from qcsane.sweep.spec import SpecError

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


# ---------------------------------------------------------------------- parsing
def test_trial_names_are_deterministic_and_name_every_grid_field(tmp_path) -> None:
    data = {
        "out": "runs/x",
        "base": {"env": "Pendulum-v1", "total_steps": 250, "steps_per_epoch": 100},
        "grid": {"quantiles": [[0.1, 0.9], [0.1, 0.5, 0.9]], "variant": ["qc-sane"], "seed": [3, 4], "gamma": [0.9]},
    }
    spec = parse_spec(data, tmp_path / "s.yaml")
    dirs = [t.dir for t in spec.trials()]
    assert dirs == [
        "Pendulum-v1/qc-sane/quantiles=0.1_0.9/gamma=0.9/seed3",
        "Pendulum-v1/qc-sane/quantiles=0.1_0.9/gamma=0.9/seed4",
        "Pendulum-v1/qc-sane/quantiles=0.1_0.5_0.9/gamma=0.9/seed3",
        "Pendulum-v1/qc-sane/quantiles=0.1_0.5_0.9/gamma=0.9/seed4",
    ]
    assert dirs == [t.dir for t in parse_spec(data, tmp_path / "s.yaml").trials()]
    first = spec.trials()[0]
    assert first.config["quantiles"] == [0.1, 0.9] and first.config["seed"] == 3 and first.config["gamma"] == 0.9
    assert first.total_steps == 250 and first.config["epochs"] == 3  # the last epoch is cut short
    assert spec.out == (tmp_path / "runs/x").resolve() and spec.retries == 1


@pytest.mark.parametrize(
    "change, key",
    [
        ({"snapshots": "yes"}, "snapshots: must be true or false"),
        ({"outt": "x"}, "outt: unknown top-level key"),
        ({"out": None}, "out: required"),
        ({"base": {"env": "Pendulum-v1", "gama": 0.9}}, "base.gama: not a Config field"),
        ({"base": {"env": "Pendulum-v1", "gamma": 2.0}}, "base.gamma"),
        ({"grid": {"seed": 3}}, "grid.seed: must be a non-empty list"),
        ({"grid": {"seed": []}}, "grid.seed: must be a non-empty list"),
        ({"grid": {"n_agents": [2, 0]}}, "grid.n_agents"),
        ({"base": {}, "grid": {"env": ["NoSuchEnv-v0"]}}, "grid.env: 'NoSuchEnv-v0' is not a registered"),
        ({"base": {}}, "base.env or grid.env: every trial needs a Gymnasium id"),
        ({"grid": {"variant": ["qcsane"]}}, "variant: 'qcsane' is not one of"),
        ({"grid": {"env": ["Pendulum-v1"]}}, "grid.env: also set in base"),
        ({"resources": {"cpu": 1}}, "resources.cpu: unknown"),
        ({"resources": {"gpus": -1}}, "resources.gpus: must be a non-negative number"),
        ({"runtime": {"threads": 2}}, "runtime.threads: unknown"),
        ({"runtime": {"backend": "fast"}}, "runtime: backend must be one of"),
        ({"studies": {"robustnes": {}}}, "studies.robustnes: unknown study"),
        ({"studies": {"robustness": {"sigma": [1]}}}, "studies.robustness.sigma: unknown setting"),
        ({"studies": {"robustness": {"sigmas": [-1]}}}, "studies.robustness: sigmas must be >= 0"),
        ({"retries": -1}, "retries: must be a non-negative integer"),
        ({"smoke": {"grids": {}}}, "smoke.grids: unknown key"),
        # what the CLI refuses, the spec refuses: one validation (issue: integrity)
        ({"studies": {"evaluate": {"episodes": -3}}}, "studies.evaluate.episodes: must be an integer >= 1, got -3"),
        ({"studies": {"robustness": {"seeds": 1.5}}}, "studies.robustness.seeds: must be an integer >= 1"),
        ({"studies": {"attack": {"spsa_samples": 0}}}, "studies.attack.spsa_samples: must be an integer >= 1, got 0"),
        ({"grid": {"seed": ["zero"]}}, "grid.seed: seed must be an integer, got 'zero'"),
        ({"grid": {"seed": [{"a": 1}]}}, "grid.seed: seed must be an integer"),
        ({"grid": {"seed": [-1]}}, "grid.seed: seed must be a non-negative integer, got -1"),
        ({"grid": {"seed": [1.5]}}, "grid.seed: seed must be an integer, got 1.5"),
        ({"base": {"env": "Pendulum-v1", "alpha": float("inf")}}, "base.alpha: alpha must be a finite number"),
        ({"base": {"env": "Pendulum-v1", "hidden_sizes": [16.7, 16]}}, "base.hidden_sizes: hidden_sizes must be a"),
        ({"base": {"env": "Pendulum-v1", "total_steps": 500.9}}, "base.total_steps: total_steps must be a positive"),
        ({"base": {"env": "Pendulum-v1", "epochs": 1e21}}, "base.epochs: epochs must be an integer, got 1e+21"),
        ({"base": {"env": "Pendulum-v1", "gamma": "0.9"}}, "base.gamma: gamma must be a finite number, got '0.9'"),
        ({"base": {"env": "CartPole-v1"}}, "base.env: CartPole-v1: action space must be a 1-D Box"),
    ],
)
def test_bad_specs_are_refused_naming_the_key(tmp_path, change, key) -> None:
    data = {"out": "x", "base": {"env": "Pendulum-v1"}, "grid": {"seed": [0]}, "smoke": {"base": {"epochs": 1}}}
    data.update(change)
    with pytest.raises(SpecError) as info:
        parse_spec(data, tmp_path / "s.yaml", smoke="smoke" in change)
    assert key in str(info.value)


def test_bad_spec_on_the_command_line(tmp_path, capsys) -> None:
    (tmp_path / "s.yaml").write_text("out: x\nbase: {env: Pendulum-v1}\ngrid: {seeds: [0]}\n")
    assert main(["sweep", str(tmp_path / "s.yaml"), "--dry-run"]) == 2
    assert "grid.seeds: not a Config field" in capsys.readouterr().err
    assert main(["sweep", str(tmp_path / "missing.yaml")]) == 2
    assert main(["sweep", "status"]) == 2


def test_extends_and_smoke_forms(tmp_path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "parent.yaml").write_text(
        "out: ../runs/p\nbase: {env: Pendulum-v1, gamma: 0.9}\ngrid: {quantiles: [[0.1, 0.9]], seed: [0, 1]}\n"
        "studies: {evaluate: {episodes: 3}}\nsmoke: {out: ../runs/p-smoke, grid: {seed: [0]}}\n"
    )
    (tmp_path / "child.yaml").write_text(
        "extends: a/parent.yaml\ngrid: {quantiles: null, n_agents: [2, 4]}\nstudies: {robustness: {seeds: 1}}\n"
    )
    child = load_spec(tmp_path / "child.yaml")
    assert child.out == (tmp_path / "runs/p").resolve()  # the parent's out, relative to the parent
    assert [t.dir for t in child.trials()][:2] == [
        "Pendulum-v1/qc-sane/n_agents=2/seed0",
        "Pendulum-v1/qc-sane/n_agents=4/seed0",
    ]
    assert child.trials()[0].config["gamma"] == 0.9 and list(child.studies) == ["robustness"]
    smoke = load_spec(tmp_path / "child.yaml", smoke=True)
    assert smoke.out == (tmp_path / "runs/p-smoke").resolve() and len(smoke.trials()) == 2
    (tmp_path / "loop.yaml").write_text("extends: loop.yaml\n")
    with pytest.raises(SpecError, match="extends itself"):
        load_spec(tmp_path / "loop.yaml")


@pytest.mark.parametrize(
    "name",
    [
        "fig4",
        "fig5",
        "table2",
        "table3",
        "hopper",
        "ablation",
        "ablation-tqc",
        "ablation-rerun",
        "halfcheetah",
        "halfcheetah-100k",
        "reacher",
        "sparse-halfcheetah",
        "sparse-levers-halfcheetah",
    ],
)
def test_the_paper_specs_parse_with_the_paper_budgets(name) -> None:
    spec = load_spec(EXPERIMENTS / f"{name}.yaml")
    trials = spec.trials()
    if name in ("fig4", "fig5"):
        assert len(trials) == 3 * 6 * 5 and {t.env for t in trials} == {"Walker2d-v5", "HalfCheetah-v5", "Reacher-v4"}
        assert all(t.total_steps == 1_000_000 for t in trials)
    if name == "fig5":
        assert spec.out == load_spec(EXPERIMENTS / "fig4.yaml").out and spec.studies["robustness"]["seeds"] == 10
    if name == "table2":
        assert [t.config["quantiles"] for t in trials] == [[0.1, 0.9], [0.1, 0.5, 0.9], [0.1, 0.9, 0.2, 0.8]]
    if name == "table3":
        assert [t.config["n_agents"] for t in trials] == [2, 3, 4]
        assert all(t.config["quantiles"] == [0.1, 0.5, 0.9] for t in trials)
    if name == "halfcheetah":  # Table I's schedule, seed-major: every partial state is a complete comparison
        assert len(trials) == 6 * 4 and all(t.total_steps == 50_000 for t in trials) and spec.snapshots
        assert [t.config["seed"] for t in trials[:6]] == [0] * 6 and len({t.variant for t in trials[:6]}) == 6
        schedule = ("steps_per_epoch", "start_steps", "update_every", "num_test_episodes")
        assert all([t.config[k] for k in schedule] == [10_000, 10_000, 50, 10] for t in trials)
    if name == "halfcheetah-100k":  # halfcheetah.yaml's schedule from step 0, in a directory of its own
        parent = load_spec(EXPERIMENTS / "halfcheetah.yaml")
        assert len(trials) == 4 * 4 and all(t.total_steps == 100_000 for t in trials) and spec.out != parent.out
        assert [t.variant for t in trials[:4]] == ["qc-sane", "qc-sane-tqc", "popsan", "sac"] and spec.snapshots
        same = {t.dir: t.config for t in parent.trials()}
        assert all({**t.config, "epochs": 0} == {**same[t.dir], "epochs": 0} for t in trials if t.dir in same)
    if name == "reacher":  # the paper's Reacher (11 state dimensions) at Table I's schedule
        assert len(trials) == 3 * 4 and {t.env for t in trials} == {"Reacher-v4"}
        assert all(t.total_steps == 50_000 and t.config["steps_per_epoch"] == 10_000 for t in trials)
    if name == "sparse-halfcheetah":  # halfcheetah.yaml's schedule and budget, the penalty's scan
        parent = {t.dir: t.config for t in load_spec(EXPERIMENTS / "halfcheetah.yaml").trials()}
        assert len(trials) == 2 * 2 * 3 and sorted({t.config["firing_weight"] for t in trials}) == [1.0, 10.0, 100.0]
        assert all(t.total_steps == 50_000 and t.config["firing_penalty"] == "sops" for t in trials)
        first = [f"HalfCheetah-v5/qc-sane/firing_weight={w}/seed0" for w in (1, 10, 100)]
        assert [t.dir for t in trials[:3]] == first  # seed-major: seed 0's six trials first
        off = {"firing_penalty": "off", "firing_weight": 1.0, "firing_target": 0.0}
        same = [{**t.config, **off} == parent[f"HalfCheetah-v5/{t.variant}/seed{t.config['seed']}"] for t in trials]
        assert all(same), "the scan differs from the unregularised runs in the penalty alone"
    if name == "sparse-levers-halfcheetah":  # fewer time steps, nothing else changed
        parent = {t.dir: t.config for t in load_spec(EXPERIMENTS / "halfcheetah.yaml").trials()}
        assert len(trials) == 2 * 2 * 2 and {t.config["firing_penalty"] for t in trials} == {"off"}
        assert all(
            {**t.config, "spike_ts": 5} == parent[f"HalfCheetah-v5/{t.variant}/seed{t.config['seed']}"] for t in trials
        )
    if name == "ablation-tqc":
        assert {t.config["critic_loss"] for t in trials} == {"tqc"} and len(trials) == 3 * 4
        assert sorted({t.config["drop_per_net"] for t in trials}) == [0, 2]
    if name == "ablation-rerun":  # the ablation's trials of 1dc2ec9, in a directory of their own
        ablation = load_spec(EXPERIMENTS / "ablation.yaml")
        assert [t.dir for t in trials] == [f"Hopper-v5/{v}/seed0" for v in ("qc-sane", "popsan", "popsan-quantile")]
        assert spec.out != ablation.out and spec.studies == ablation.studies
        same = {t.dir: t.config for t in ablation.trials()}
        assert all(t.config == same[t.dir] for t in trials)
    limit = 600 if name == "halfcheetah-100k" else 500
    assert all(t.total_steps <= limit for t in load_spec(EXPERIMENTS / f"{name}.yaml", smoke=True).trials())


# ---------------------------------------------------------------------- running
def _metrics(path: Path) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k not in ("time_s", "fps")} for r in read_csv(path)]


@pytest.mark.slow
def test_sweep_retries_reports_failures_skips_done_trials_and_resumes(
    tmp_path, tiny_spec, user_envs, monkeypatch, capsys
) -> None:
    """The fault comes from outside: a user's environment (``module:Name-v0``) that raises in seed 1's run."""
    env = f"{user_envs}:Fragile-v0"
    tiny_spec(tmp_path, base={"env": env, "max_ep_len": 50})
    path = str(tmp_path / "sweep.yaml")
    monkeypatch.setenv("QCSANE_TEST_FAULT", "raise")
    monkeypatch.setenv("QCSANE_TEST_FAULT_SEED", "1")
    assert main(["sweep", path, "--workers", "2"]) == 3  # not everything finished
    out = capsys.readouterr().out
    assert f"failed   {env}/sac/seed1 (attempts 2): RuntimeError: Fragile-v0: injected environment failure" in out
    assert "2 done, 0 running, 2 failed, 0 pending" in out
    assert main(["sweep", "status", path, "--json"]) == 3  # not all done: the exit status says so
    status = json.loads(capsys.readouterr().out)
    assert (status["done"], status["failed"], status["pending"], status["running"]) == (2, 2, 0, 0)
    failed = {t["dir"]: t for t in status["trials"] if t["status"] == "failed"}
    assert sorted(failed) == [f"{env}/qc-sane/seed1", f"{env}/sac/seed1"]
    assert "injected environment failure" in failed[f"{env}/sac/seed1"]["error"]
    assert failed[f"{env}/sac/seed1"]["attempts"] == 2
    done_dir = tmp_path / f"out/{env}/qc-sane/seed0"
    stamps = {p: p.stat().st_mtime_ns for p in done_dir.rglob("*") if p.is_file() and p.name != "run.lock"}
    monkeypatch.delenv("QCSANE_TEST_FAULT")
    assert main(["sweep", path, "--workers", "2"]) == 0
    out = capsys.readouterr().out
    assert "4 done, 0 running, 0 failed, 0 pending" in out
    after = {p: p.stat().st_mtime_ns for p in done_dir.rglob("*") if p.is_file() and p.name != "run.lock"}
    assert after == stamps  # skipped, untouched
    assert json.loads((tmp_path / f"out/{env}/sac/seed1/trial.json").read_text())["attempts"] == 3
    assert (tmp_path / f"out/{env}/sac/seed1/evaluate.json").exists()
    # episodes of the user's env keep its registered time limit (50) through a sweep too
    assert json.loads((tmp_path / f"out/{env}/sac/seed1/evaluate.json").read_text())["lengths"] == [[50]]


@pytest.mark.slow
def test_a_worker_killed_by_a_signal_is_failed_with_the_signal(tmp_path, tiny_spec, user_envs, monkeypatch, capsys):
    env = f"{user_envs}:Fragile-v0"
    tiny_spec(tmp_path, base={"env": env, "max_ep_len": 50}, grid={"variant": ["sac"], "seed": [0]}, retries=0)
    path = str(tmp_path / "sweep.yaml")
    monkeypatch.setenv("QCSANE_TEST_FAULT", "kill")
    monkeypatch.setenv("QCSANE_TEST_FAULT_SEED", "0")
    assert main(["sweep", path, "--workers", "1"]) == 3
    assert "worker process killed by signal 9 (SIGKILL)" in capsys.readouterr().out
    run = tmp_path / f"out/{env}/sac/seed0"
    state = json.loads((run / "trial.json").read_text())
    assert state["status"] == "failed" and state["exit"] == {"signal": 9, "name": "SIGKILL"}
    assert main(["sweep", "status", path, "--json"]) == 3
    (trial,) = json.loads(capsys.readouterr().out)["trials"]
    assert trial["status"] == "failed" and trial["exit"]["signal"] == 9
    monkeypatch.delenv("QCSANE_TEST_FAULT")
    assert main(["sweep", path, "--workers", "1"]) == 0


@pytest.mark.slow
def test_an_interrupted_trial_resumes_exactly(tmp_path, tiny_spec, monkeypatch) -> None:
    from qcsane.train import Trainer

    tiny_spec(tmp_path, grid={"variant": ["qc-sane"], "seed": [0]}, studies={})
    spec = load_spec(tmp_path / "sweep.yaml")
    (trial,) = spec.trials()
    run = spec.out / trial.dir
    whole = tmp_path / "whole"
    whole.mkdir()
    tiny_spec(whole, grid={"variant": ["qc-sane"], "seed": [0]}, studies={})
    reference = load_spec(whole / "sweep.yaml")
    assert run_sweep(reference, workers=1)[0].status == "done"

    original = Trainer.run
    monkeypatch.setattr(Trainer, "run", lambda self, total=None, callback=None: original(self, total, lambda r: False))
    with pytest.raises(trial_mod.TrialInterrupted):
        trial_mod.run_trial(spec, trial)  # stops after its first epoch, checkpoint saved
    status, detail = trial_mod.trial_status(spec, trial)
    assert status == "pending" and "interrupted at step 100" in str(detail)
    assert len(read_csv(run / "metrics.csv")) == 1
    monkeypatch.setattr(Trainer, "run", original)
    assert run_sweep(spec, workers=1)[0].status == "done"
    assert _metrics(run / "metrics.csv") == _metrics(reference.out / trial.dir / "metrics.csv")


@pytest.mark.slow
@pytest.mark.parametrize("stop", ["SIGINT", "SIGTERM"])
def test_ctrl_c_or_sigterm_stops_a_sweep_with_checkpoints_and_a_rerun_finishes_it(tmp_path, tiny_spec, user_envs, stop):
    """SIGINT as Ctrl-C at a terminal delivers it; SIGTERM (kill, a scheduler) to a sweep started as a
    script's ``cmd &`` starts it, with SIGINT ignored. Either stops every trial with a checkpoint."""
    import signal
    import time

    # a slow environment (20 ms a step, about 3 s an epoch) only while interrupted: the run is still going
    # when the signal arrives, even on a starved machine, and the rerun finishes fast
    env = f"{user_envs}:Drift-v0"
    tiny_spec(tmp_path, base={"env": env, "epochs": 6}, grid={"variant": ["sac"], "seed": [0]}, studies={})
    spec_file = tmp_path / "sweep.yaml"
    spec = load_spec(spec_file)
    cmd = [sys.executable, "-m", "qcsane", "sweep", str(spec_file), "--workers", "1"]
    # the child's SIGINT set explicitly, whatever an earlier test left in this process (an ignored SIGINT
    # is inherited across exec, and Python then never raises KeyboardInterrupt)
    sigint = signal.SIG_DFL if stop == "SIGINT" else signal.SIG_IGN
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "QCSANE_TEST_STEP_SLEEP": "0.02"},
        preexec_fn=lambda: signal.signal(signal.SIGINT, sigint),
    )
    run = spec.out / spec.trials()[0].dir
    deadline = time.time() + 600  # a new process imports torch and trains an epoch first: slow on a busy machine
    while not (run / "checkpoint.json").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert (run / "checkpoint.json").exists(), "the trial wrote no checkpoint to interrupt"
    proc.send_signal(getattr(signal, stop))
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 128 + getattr(signal, stop), out
    state = json.loads((run / "trial.json").read_text())
    assert state["status"] == "interrupted" and "interrupted at step" in state["error"], state
    assert lock_state(run)[0] == "free" and "interrupted" in out
    stopped_at = json.loads((run / "checkpoint.json").read_text())["step"]
    assert 0 < stopped_at < 600
    assert main(["sweep", str(spec_file)]) == 0  # resumed from the checkpoint, then finished
    assert len(read_csv(run / "metrics.csv")) == 6


@pytest.mark.slow
def test_sigterm_during_a_trials_studies_stops_it_there_and_a_rerun_finishes_them(tmp_path, tiny_spec, user_envs):
    """A sweep a script started (SIGINT ignored, inherited by its workers) stopped while a worker runs a study,
    where no trainer's handler listens: the worker stops too, instead of finishing the study unseen."""
    import signal
    import time

    env = f"{user_envs}:Drift-v0"
    studies = {"evaluate": {"episodes": 40}}  # 40 episodes of 40 slow steps: about 30 s
    tiny_spec(tmp_path, base={"env": env, "epochs": 1}, grid={"variant": ["sac"], "seed": [0]}, studies=studies)
    spec_file = tmp_path / "sweep.yaml"
    spec = load_spec(spec_file)
    proc = subprocess.Popen(
        [sys.executable, "-m", "qcsane", "sweep", str(spec_file), "--workers", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "QCSANE_TEST_STEP_SLEEP": "0.02"},
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    run = spec.out / spec.trials()[0].dir
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:  # trained: the worker is in its study now
        if (run / "trial.json").exists() and "trained" in json.loads((run / "trial.json").read_text()):
            break
        time.sleep(0.1)
    sent = time.time()
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 143, out
    assert time.time() - sent < 60, "the sweep waited for its worker to finish the study"
    state = json.loads((run / "trial.json").read_text())
    assert state["status"] == "interrupted" and not (run / "evaluate.json").exists(), state
    assert lock_state(run)[0] == "free"
    assert main(["sweep", str(spec_file)]) == 0
    assert len(json.loads((run / "evaluate.json").read_text())["returns"][0]) == 40


@pytest.mark.slow
def test_a_larger_budget_continues_done_trials_exactly(tmp_path, tiny_spec) -> None:
    # the budget as total_steps (as experiments/halfcheetah-100k.yaml raises it), the fresh run as epochs
    for folder, key, value in ((tmp_path / "grow", "total_steps", None), (tmp_path / "fresh", "epochs", 3)):
        folder.mkdir()
        tiny_spec(folder, grid={"variant": ["qc-sane"], "seed": [0]})
        data = yaml.safe_load((folder / "sweep.yaml").read_text())
        spe = int(data["base"]["steps_per_epoch"])
        data["base"][key] = value if value is not None else 2 * spe
        (folder / "sweep.yaml").write_text(yaml.safe_dump(data))
        assert main(["sweep", str(folder / "sweep.yaml"), "--workers", "1"]) == 0
    grow = load_spec(tmp_path / "grow" / "sweep.yaml")
    run = grow.out / grow.trials()[0].dir
    evaluated = (run / "evaluate.json").stat().st_mtime_ns
    data = yaml.safe_load((tmp_path / "grow" / "sweep.yaml").read_text())
    data["base"]["total_steps"] = 3 * spe  # continues from the last checkpoint: not refused, not retrained
    (tmp_path / "grow" / "sweep.yaml").write_text(yaml.safe_dump(data))
    assert main(["sweep", str(tmp_path / "grow" / "sweep.yaml"), "--workers", "1"]) == 0
    fresh = load_spec(tmp_path / "fresh" / "sweep.yaml")
    assert _metrics(run / "metrics.csv") == _metrics(fresh.out / fresh.trials()[0].dir / "metrics.csv")
    assert (run / "evaluate.json").stat().st_mtime_ns != evaluated  # the study of the older model is redone
    assert json.loads((run / "config.json").read_text())["config"]["epochs"] == 3
    data["base"].update(gamma=0.9, total_steps=4 * spe)  # any other change is refused, naming the field
    (tmp_path / "grow" / "sweep.yaml").write_text(yaml.safe_dump(data))
    assert main(["sweep", str(tmp_path / "grow" / "sweep.yaml"), "--workers", "1"]) == 3
    assert "gamma (trained 0.99, spec 0.9)" in json.loads((run / "trial.json").read_text())["error"]


@pytest.mark.slow
def test_a_worker_forked_from_the_server_trains_as_a_spawned_one(tmp_path, tiny_spec, monkeypatch, capsys) -> None:
    runs = {}
    for method in ("forkserver", "spawn"):
        (tmp_path / method).mkdir()
        tiny_spec(tmp_path / method, grid={"variant": ["qc-sane"], "seed": [0]}, studies={})
        monkeypatch.setenv("QCSANE_SWEEP_START", method)
        assert main(["sweep", str(tmp_path / method / "sweep.yaml"), "--workers", "1"]) == 0
        spec = load_spec(tmp_path / method / "sweep.yaml")
        runs[method] = _metrics(spec.out / spec.trials()[0].dir / "metrics.csv")
    assert runs["forkserver"] == runs["spawn"] and runs["spawn"]
    monkeypatch.setenv("QCSANE_SWEEP_START", "threads")
    (tmp_path / "bad").mkdir()
    tiny_spec(tmp_path / "bad", grid={"variant": ["qc-sane"], "seed": [0]}, studies={})
    capsys.readouterr()
    assert main(["sweep", str(tmp_path / "bad" / "sweep.yaml"), "--workers", "1"]) == 2
    assert "QCSANE_SWEEP_START='threads'" in capsys.readouterr().err


@pytest.mark.slow
def test_a_finished_trial_with_other_settings_in_the_spec_is_refused_not_reported_done(tmp_path, tiny_spec, capsys):
    tiny_spec(tmp_path, grid={"variant": ["sac"], "seed": [0]})
    path = tmp_path / "sweep.yaml"
    assert main(["sweep", str(path), "--workers", "1"]) == 0
    spec = load_spec(path)
    run = spec.out / spec.trials()[0].dir
    data = yaml.safe_load(path.read_text())
    data["base"]["gamma"] = 0.9
    path.write_text(yaml.safe_dump(data))
    capsys.readouterr()
    assert main(["sweep", "status", str(path)]) == 3  # status alone already says so, before anything runs
    assert "1 failed" in (out := capsys.readouterr().out) and "gamma (trained 0.99, spec 0.9)" in out
    assert main(["sweep", str(path), "--workers", "1"]) == 3
    state = json.loads((run / "trial.json").read_text())
    assert state["status"] == "failed" and state["config"]["gamma"] == 0.99  # the record keeps what trained
    assert json.loads((run / "config.json").read_text())["config"]["gamma"] == 0.99


@pytest.mark.slow
def test_a_budget_ending_inside_an_epoch_is_continued_exactly_by_a_longer_one(tmp_path, tiny_spec) -> None:
    """250 steps in epochs of 100 stop at 250 without a test there; a budget of 290 then continues exactly: the
    trial is the one a budget of 290 trains at once. A run that tested at 250 (an older qcsane) is refused."""
    import torch

    from qcsane.model_file import read_model

    tiny_spec(tmp_path, base={"total_steps": 250}, grid={"variant": ["sac"], "seed": [0]})
    path = tmp_path / "sweep.yaml"
    assert main(["sweep", str(path), "--workers", "1"]) == 0
    data = yaml.safe_load(path.read_text())
    straight = {**data, "out": str(tmp_path / "straight"), "base": {**data["base"], "total_steps": 290}}
    (tmp_path / "straight.yaml").write_text(yaml.safe_dump(straight))
    assert main(["sweep", str(tmp_path / "straight.yaml"), "--workers", "1"]) == 0
    spec = load_spec(path)
    run = spec.out / spec.trials()[0].dir
    assert [r["step"] for r in read_csv(run / "metrics.csv")] == ["100", "200"]
    data["base"]["total_steps"] = 290
    path.write_text(yaml.safe_dump(data))
    assert main(["sweep", str(path), "--workers", "1"]) == 0
    other = load_spec(tmp_path / "straight.yaml")
    twice, once = run / "model_last.pt", other.out / other.trials()[0].dir / "model_last.pt"
    for a, b in zip(read_model(twice)[2]["actor"].values(), read_model(once)[2]["actor"].values()):
        assert torch.equal(a, b)
    with open(run / "metrics.csv", "a") as fh:  # what an older qcsane wrote: a test where its budget ended
        fh.write(open(run / "metrics.csv").read().splitlines()[-1].replace("200,", "290,", 1) + "\n")
    data["base"]["total_steps"] = 390
    path.write_text(yaml.safe_dump(data))
    status, detail = trial_mod.trial_status(load_spec(path), load_spec(path).trials()[0])
    assert status == "failed" and "finished a budget of 290 steps inside an epoch of 100 steps" in str(detail)


@pytest.mark.slow
def test_a_trial_held_by_another_process_is_reported_running(tmp_path, tiny_spec, hold_lock) -> None:
    tiny_spec(tmp_path, grid={"variant": ["sac"], "seed": [0]})
    spec = load_spec(tmp_path / "sweep.yaml")
    (trial,) = spec.trials()
    run = spec.out / trial.dir
    holder = hold_lock(run)
    status, detail = trial_mod.trial_status(spec, trial)
    assert status == "running" and detail is not None and f"pid {holder.pid} on {os.uname().nodename}" in detail
    (outcome,) = run_sweep(spec, workers=1)
    assert outcome.status == "running" and not (run / "config.json").exists()  # left alone


@pytest.mark.slow
def test_collect_copies_the_done_trials_small_files_only_and_only_what_changed(tmp_path, tiny_spec, capsys) -> None:
    tiny_spec(tmp_path, grid={"variant": ["sac"], "seed": [0]}, snapshots=True)
    spec_path = tmp_path / "sweep.yaml"
    assert main(["sweep", str(spec_path), "--workers", "1"]) == 0
    data = yaml.safe_load(spec_path.read_text())
    data["grid"]["seed"] = [0, 1]  # seed 1 is pending: left out and named
    (tmp_path / "more.yaml").write_text(yaml.safe_dump(data))
    spec = load_spec(tmp_path / "more.yaml")
    run = spec.out / spec.trials()[0].dir
    assert (run / "models").is_dir() and any(run.glob("checkpoint_*/"))  # what must be left behind exists
    dest = tmp_path / "kept"
    capsys.readouterr()
    assert main(["sweep", "collect", str(tmp_path / "more.yaml"), str(dest)]) == 3
    out = capsys.readouterr().out
    seed1 = spec.trials()[1].dir
    assert f"pending  {seed1}  (not done: left out)" in out and not (dest / seed1).exists()
    kept = dest / spec.trials()[0].dir
    names = sorted(str(p.relative_to(kept)) for p in kept.rglob("*") if p.is_file())
    assert names == ["checkpoint.json", "config.json", "evaluate.json", "metrics.csv", "trial.json"]
    assert all((kept / n).read_bytes() == (run / n).read_bytes() for n in names)
    assert "5 new, 0 updated, 0 unchanged files" in out
    # again: nothing rewritten; a changed copy is replaced and said so; a file only in DEST stays
    stamps = {n: (kept / n).stat().st_mtime_ns for n in names if n != "metrics.csv"}
    (kept / "metrics.csv").write_text("edited\n")
    (kept / "notes.txt").write_text("mine")
    assert main(["sweep", "collect", str(tmp_path / "more.yaml"), str(dest)]) == 3
    out = capsys.readouterr().out
    assert f"updated  {spec.trials()[0].dir}/metrics.csv" in out and "0 new, 1 updated, 4 unchanged" in out
    assert (kept / "metrics.csv").read_bytes() == (run / "metrics.csv").read_bytes()
    assert {n: (kept / n).stat().st_mtime_ns for n in stamps} == stamps and (kept / "notes.txt").exists()
    # the report reads the copy as it reads the runs
    assert main(["report", str(dest), "--out", str(tmp_path / "r1")]) == 0
    assert main(["report", str(spec.out), "--out", str(tmp_path / "r2")]) == 0
    assert (tmp_path / "r1/returns.csv").read_text() == (tmp_path / "r2/returns.csv").read_text()
    # --zoo: each done trial's best model also goes into the trained-agent folder, once
    assert main(["sweep", "collect", str(tmp_path / "more.yaml"), str(dest), "--zoo", str(tmp_path / "zoo")]) == 3
    entry = tmp_path / "zoo" / spec.trials()[0].dir
    assert f"zoo      {entry}" in capsys.readouterr().out and (entry / "model.pt").is_file()
    assert json.loads((entry / "entry.json").read_text())["variant"] == "sac"
    assert main(["sweep", "collect", str(tmp_path / "more.yaml"), str(dest), "--zoo", str(tmp_path / "zoo")]) == 3
    assert "in zoo" in capsys.readouterr().out
    # a trial whose small files alone came back (from a repository) keeps its zoo entry; another model in an
    # entry is a warning naming the trial, not the end of the collection
    from qcsane.model import Model

    only = tmp_path / "only.yaml"
    only.write_text(yaml.safe_dump({**data, "grid": {**data["grid"], "seed": [0]}}))
    (run / "model_best.pt").rename(tmp_path / "best.pt")
    assert main(["sweep", "collect", str(only), str(dest), "--zoo", str(tmp_path / "zoo")]) == 0
    assert f"in zoo   {spec.trials()[0].dir} (its models are not in the run directory" in capsys.readouterr().out
    other = Model.load(tmp_path / "best.pt")
    other.steps_trained = 1  # another model than the entry's
    other.save(run / "model_best.pt")
    assert main(["sweep", "collect", str(only), str(dest), "--zoo", str(tmp_path / "zoo")]) == 3
    err = capsys.readouterr().err
    assert f"warning: {spec.trials()[0].dir} not added to the zoo:" in err and "holds another model" in err
    assert main(["sweep", "collect", str(spec_path), str(spec.out)]) == 2  # into itself: refused
    assert "is the sweep's own directory" in capsys.readouterr().err
    (tmp_path / "a_file").write_text("")
    assert main(["sweep", "collect", str(spec_path), str(tmp_path / "a_file")]) == 2  # not a folder: one line
    assert "is a file, not a folder" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("names", [("fig4", "fig5"), ("table2",), ("table3",)])
def test_smoke_specs_run_end_to_end(names, tmp_path, capsys) -> None:
    """Each paper spec's smoke form, through the CLI with the local backend, into a temp copy.

    Fig. 5 extends Fig. 4: run after it, it adds the robustness grids without training again.
    """
    for f in EXPERIMENTS.glob("*.yaml"):
        text = f.read_text().replace("../runs/", str(tmp_path / "runs") + "/")
        (tmp_path / f.name).write_text(text)
    stamps: dict[Path, int] = {}
    for name in names:
        assert main(["sweep", str(tmp_path / f"{name}.yaml"), "--smoke", "--json"]) == 0
        status = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        spec = load_spec(tmp_path / f"{name}.yaml", smoke=True)
        assert status["done"] == len(spec.trials()) and status["failed"] == 0
        first = spec.out / spec.trials()[0].dir
        for study in spec.studies:
            assert (first / ("robustness_summary.csv" if study == "robustness" else "evaluate.json")).exists()
        metrics = {p: p.stat().st_mtime_ns for p in spec.out.rglob("metrics.csv")}
        assert all(metrics[p] == t for p, t in stamps.items())  # trained trials were reused, not retrained
        stamps = metrics


@pytest.mark.slow
def test_smoke_spec_through_ray(tmp_path, capsys) -> None:
    pytest.importorskip("ray.tune")
    text = (EXPERIMENTS / "hopper.yaml").read_text().replace("../runs/", str(tmp_path / "runs") + "/")
    (tmp_path / "hopper.yaml").write_text(text)
    code = main(["sweep", str(tmp_path / "hopper.yaml"), "--smoke", "--backend", "ray", "--workers", "2"])
    out = capsys.readouterr().out
    assert code == 0 and "3 done, 0 running, 0 failed, 0 pending" in out
    assert all(
        (tmp_path / "runs/hopper-smoke" / t / "robustness_summary.csv").exists()
        for t in ("Hopper-v5/qc-sane/seed0", "Hopper-v5/popsan/seed0", "Hopper-v5/sac/seed0")
    )


@pytest.mark.slow
def test_an_unfinished_trial_is_carried_through_the_repository_and_resumes_exactly(tmp_path, tiny_spec, capsys):
    """A bare machine each session: the checkpoint goes into the repository, comes back, and resumes exactly."""
    import shutil

    tiny_spec(tmp_path, grid={"variant": ["qc-sane"], "seed": [0]})
    first = tmp_path / "sweep.yaml"
    data = yaml.safe_load(first.read_text())
    spe = int(data["base"]["steps_per_epoch"])
    data["base"]["total_steps"] = spe
    first.write_text(yaml.safe_dump(data))
    assert main(["sweep", str(first), "--workers", "1"]) == 0
    data["base"]["total_steps"] = 2 * spe  # the same trial, not done at this budget: its checkpoint resumes it
    longer = tmp_path / "longer.yaml"
    longer.write_text(yaml.safe_dump(data))
    spec = load_spec(longer)
    trial = spec.trials()[0].dir
    untouched = tmp_path / "untouched"
    shutil.copytree(spec.out, untouched)
    carry = tmp_path / "repo" / "carry"
    capsys.readouterr()
    assert main(["sweep", "collect", str(longer), str(tmp_path / "repo" / "kept"), "--carry", str(carry)]) == 3
    assert f"carried  {trial} (checkpoint of step {spe})" in capsys.readouterr().out
    kept = sorted(p.name for p in (carry / trial).iterdir())
    assert kept == sorted(
        ["checkpoint.json", "config.json", "metrics.csv", "model_best.pt", "trial.json", f"checkpoint_{spe:09d}"]
    )
    shutil.rmtree(spec.out)  # the next session's machine: nothing but the repository
    assert main(["sweep", "restore", str(longer), str(carry)]) == 0
    assert f"restored {trial} (checkpoint of step {spe})" in capsys.readouterr().out
    assert main(["sweep", str(longer), "--workers", "1"]) == 0
    data["out"] = str(untouched)  # the same continuation where the machine kept everything
    (tmp_path / "kept.yaml").write_text(yaml.safe_dump(data))
    assert main(["sweep", str(tmp_path / "kept.yaml"), "--workers", "1"]) == 0
    assert _metrics(spec.out / trial / "metrics.csv") == _metrics(untouched / trial / "metrics.csv")
    assert main(["sweep", "collect", str(longer), str(tmp_path / "repo" / "kept"), "--carry", str(carry)]) == 0
    assert f"uncarried {trial} (done)" in capsys.readouterr().out and not (carry / trial).exists()
    assert main(["sweep", "restore", str(longer), str(tmp_path / "nothing")]) == 2
