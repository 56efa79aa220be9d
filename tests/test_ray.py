"""Sweeps on Ray Tune when things go wrong: a graceful stop reaches the trainer, a node dies mid-trial.

Everything runs on 127.0.0.1 (Ray told it is no cluster, so every server listens on
loopback), with no usage statistics and no dashboard.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from qcsane.files import read_csv
from qcsane.sweep import load_spec, run_sweep
from qcsane.sweep.trial import read_state

pytestmark = pytest.mark.slow
LOOPBACK = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}


def _metrics(path: Path) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k not in ("time_s", "fps")} for r in read_csv(path)]


def _wait_for(path: Path, timeout: float = 300) -> None:
    deadline = time.time() + timeout
    while not path.exists():
        assert time.time() < deadline, f"{path} did not appear"
        time.sleep(0.2)


@pytest.mark.parametrize("stop", ["SIGINT", "SIGTERM"])
def test_ctrl_c_or_sigterm_of_a_ray_sweep_reaches_the_trainer_which_checkpoints(
    tmp_path, tiny_spec, user_envs, stop
) -> None:
    """SIGINT as at a terminal; SIGTERM to a sweep a script started (SIGINT ignored): Tune's graceful stop."""
    pytest.importorskip("ray.tune")
    env = f"{user_envs}:Drift-v0"  # slow (20 ms a step) while interrupted, so the signal arrives mid-run
    tiny_spec(tmp_path, base={"env": env, "epochs": 6}, grid={"variant": ["sac"], "seed": [0]}, studies={})
    spec = load_spec(tmp_path / "sweep.yaml")
    run = spec.out / spec.trials()[0].dir
    cmd = [sys.executable, "-m", "qcsane", "sweep", str(tmp_path / "sweep.yaml"), "--backend", "ray", "--workers", "1"]
    sigint = signal.SIG_DFL if stop == "SIGINT" else signal.SIG_IGN  # see test_sweep's Ctrl-C test
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, **LOOPBACK, "QCSANE_TEST_STEP_SLEEP": "0.02"},
        preexec_fn=lambda: signal.signal(signal.SIGINT, sigint),
    )
    _wait_for(run / "checkpoint.json")  # the first epoch is done: the trainer runs inside a Tune actor
    proc.send_signal(getattr(signal, stop))
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 128 + getattr(signal, stop), out
    state = read_state(run)
    assert state["status"] == "interrupted", state
    step = json.loads((run / "checkpoint.json").read_text())["step"]
    assert f"interrupted at step {step}" in state["error"] and 100 <= step < 600
    assert run_sweep(spec, workers=1)[0].status == "done"  # resumed from the stop's checkpoint
    assert len(read_csv(run / "metrics.csv")) == 6


def test_a_node_dying_mid_trial_is_retried_on_another_node_and_resumes(tmp_path, tiny_spec, monkeypatch) -> None:
    """Head (no CPUs) and worker B; once the trial has a checkpoint, worker A joins and B is killed.

    Tune retries the trial on A, which takes over the dead holder's lock and resumes from the
    checkpoint (the run directory is on storage both see); the result equals an uninterrupted run.
    """
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    for key, value in LOOPBACK.items():
        monkeypatch.setenv(key, value)
    grid = {"variant": ["sac"], "seed": [0]}
    (tmp_path / "whole").mkdir()
    tiny_spec(tmp_path / "whole", base={"epochs": 12}, grid=grid, studies={})
    reference = load_spec(tmp_path / "whole" / "sweep.yaml")
    assert run_sweep(reference, workers=1)[0].status == "done"
    tiny_spec(tmp_path, base={"epochs": 12}, grid=grid, studies={}, retries=2)
    spec = load_spec(tmp_path / "sweep.yaml")
    run = spec.out / spec.trials()[0].dir

    args = {"node_ip_address": "127.0.0.1", "include_dashboard": False}
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, **args}, enable_token_auth=False)
    try:
        node_b = cluster.add_node(num_cpus=1, node_ip_address="127.0.0.1")
        ray.init(address=cluster.address, log_to_driver=False)
        outcomes: list = []
        sweep = threading.Thread(target=lambda: outcomes.extend(run_sweep(spec, backend="ray", workers=1)), daemon=True)
        sweep.start()  # the sweep in a thread: Ray adds and removes nodes from the main thread only
        _wait_for(run / "checkpoint.json")
        killed = json.loads((run / "checkpoint.json").read_text())["step"]
        cluster.add_node(num_cpus=1, node_ip_address="127.0.0.1")  # A
        cluster.remove_node(node_b, allow_graceful=False)  # B dies: its processes are killed
        sweep.join(timeout=600)
        (outcome,) = outcomes
    finally:
        ray.shutdown()
        cluster.shutdown()
    assert killed < 1200  # B died mid-trial
    assert outcome.status == "done", outcome
    assert read_state(run)["attempts"] >= 2
    assert _metrics(run / "metrics.csv") == _metrics(reference.out / reference.trials()[0].dir / "metrics.csv")
    from qcsane.sweep.trial import sweep_status

    assert sweep_status(spec)["done"] == 1


def test_trials_finished_on_another_node_count_as_done_without_shared_storage(tmp_path, tiny_spec) -> None:
    """What Tune reports of a trial is written where the driver can see it when the trial's files are elsewhere."""
    from types import SimpleNamespace

    from qcsane.sweep import runner
    from qcsane.sweep.trial import sweep_status

    tiny_spec(tmp_path, grid={"variant": ["sac"], "seed": [0]})
    spec = load_spec(tmp_path / "sweep.yaml")
    (trial,) = spec.trials()
    remote = {"status": "done", "trained": trial.total_steps, "config": trial.config, "attempts": 1}
    remote["studies"] = spec.studies
    result = SimpleNamespace(
        config={"trial": trial.dir}, metrics={"state": json.dumps(remote), "node": "b"}, error=None
    )
    runner._record_remote(spec, {trial.dir: trial}, [result])
    assert sweep_status(spec)["done"] == 1 and read_state(spec.out / trial.dir)["files_on"] == "b"
