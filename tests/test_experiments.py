"""The provenance scripts of experiments/ answer their question on a run (they run on other commits' code, so
they are scripts, not CLI commands): retrain_first_epoch.py and trace_updates.py."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from qcsane.cli import main
from tests.test_cli import TRAIN

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str, *argv: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    return subprocess.run(
        [sys.executable, str(ROOT / "experiments" / name), *argv], capture_output=True, text=True, env=env, timeout=600
    )


@pytest.mark.slow
def test_first_epoch_retrain_and_update_traces_find_where_trainings_part(tmp_path) -> None:
    run = tmp_path / "run"
    train = [*TRAIN, "--out", str(run)]
    train[train.index("popsan")] = "qc-sane"  # three agents: a trace names which one parts
    assert main(train) == 0
    done = _script("retrain_first_epoch.py", str(run))
    assert done.returncode == 0 and "columns compared; bit for bit" in done.stdout, done.stderr

    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    for out in (a, b):
        traced = _script("trace_updates.py", str(run), str(out))
        assert traced.returncode == 0 and "50 updates traced" in traced.stdout, traced.stderr
    same = _script("trace_updates.py", "--compare", str(a), str(b))
    assert "parameters equal after each of the 50 updates both traced" in same.stdout
    assert "loss_pi: differs in 0 of 50 updates" in same.stdout

    trace = dict(np.load(b))
    for k in range(30, 50):  # agent 1 parts after update 30, as a rare flipped spike would make it
        trace[f"hash{k}"][1] += 1
    trace["stat12_loss_pi"] = trace["stat12_loss_pi"] + 1e-6  # a logged value summed otherwise
    np.savez(b, **trace)
    parted = _script("trace_updates.py", "--compare", str(a), str(b)).stdout
    assert "parameters equal through update 29; after update 30 they differ in agent 1\n" in parted
    assert "loss_pi: differs in 1 of 50 updates (first at update 12)" in parted

    assert _script("trace_updates.py", str(tmp_path), str(a)).returncode != 0  # not a run: the usage
    missing = _script("trace_updates.py", "--compare", str(a), str(tmp_path / "none.npz"))
    assert missing.returncode == 2 and missing.stderr.strip() == f"no trace at {tmp_path / 'none.npz'}"
