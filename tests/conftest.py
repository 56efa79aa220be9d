"""Shared fixtures: small configs, random batches, the Walker2d spaces. Tiers: ``-m "not slow"`` is the fast one."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from qcsane import bench
from qcsane.envs import SpaceSpec
from qcsane.runtime import Runtime

torch.set_num_threads(1)
# and one in every process a test starts (the CLI, sweep workers, Ray tasks, examples): their tiny networks
# gain nothing from a second thread, and two threads beside a busy core ran 30x slower (docs' quickstart)
os.environ.setdefault("OMP_NUM_THREADS", "1")
# Ray in the tests serves this machine alone: every server on 127.0.0.1, no usage statistics. Ray reads
# these when it is imported, so they are set before any test imports it.
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

WALKER = SpaceSpec("Walker2d-v5", 17, 6, (-1.0,) * 6, (1.0,) * 6)
TINY_TRAINING: dict[str, Any] = dict(
    hidden_sizes=(24, 24),
    steps_per_epoch=150,
    start_steps=100,
    update_after=100,
    update_every=25,
    batch_size=32,
    replay_size=1000,
    num_test_episodes=2,
    max_ep_len=200,
)
"""Config fields of a training run that takes seconds (a few hundred steps, tiny networks)."""


@pytest.fixture
def walker_spec() -> SpaceSpec:
    return WALKER


@pytest.fixture
def batch() -> Callable[..., dict[str, np.ndarray]]:
    """batch(spec, size=32, seed=0): a synthetic replay batch with 10% terminals."""

    def make(spec: SpaceSpec, batch_size: int = 32, seed: int = 0) -> dict[str, np.ndarray]:
        return bench.random_batch(spec, batch_size, seed, done_fraction=0.1)

    return make


@pytest.fixture(scope="session")
def tiny() -> Callable[..., dict[str, Any]]:
    """tiny(**overrides): the Config fields of a seconds-long training run."""
    return lambda **overrides: {**TINY_TRAINING, **overrides}


@pytest.fixture(scope="session")
def cpu() -> Runtime:
    """Eager kernels on the CPU: what every test uses unless it tests compilation."""
    return Runtime(device="cpu", backend="stacked")


@pytest.fixture
def tiny_agent(tiny, cpu) -> Callable[..., Any]:
    """tiny_agent(preset="qc-sane", env="InvertedPendulum-v5", **config_overrides): a QCSANE for a seconds-long run."""
    from qcsane import QCSANE, Config

    def make(preset: str = "qc-sane", env: Any = "InvertedPendulum-v5", **overrides: Any) -> QCSANE:
        return QCSANE(env, Config.preset(preset, **tiny(**overrides)), cpu)

    return make


HOLD = textwrap.dedent(
    """
    import sys, time
    from qcsane.rundir.lock import RunLock
    lock = RunLock(sys.argv[1]).acquire()
    print("held", flush=True)
    time.sleep(120)
    """
)


@pytest.fixture
def hold_lock() -> Iterator[Callable[[Path], subprocess.Popen]]:
    """hold_lock(run_dir): a process that takes the run's lock and keeps it (killed at the test's end)."""
    procs: list[subprocess.Popen] = []

    def start(run: Path) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-c", HOLD, str(run)], stdout=subprocess.PIPE, text=True)
        procs.append(proc)
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        return proc

    yield start
    for proc in procs:
        proc.kill()
        proc.wait()


PYENVS = Path(__file__).parent / "data" / "pyenvs"


@pytest.fixture
def user_envs(monkeypatch) -> str:
    """Puts tests/data/pyenvs (the module qcsane_test_envs) on sys.path and PYTHONPATH; returns the module name."""
    monkeypatch.syspath_prepend(str(PYENVS))
    import os

    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(PYENVS), os.environ.get("PYTHONPATH")])))
    return "qcsane_test_envs"


# a Pendulum run of 200 steps with tiny networks: the tiny fields, made smaller
SMALLER = dict(epochs=2, steps_per_epoch=100, start_steps=50, update_after=50, batch_size=16, hidden_sizes=[8, 8])


@pytest.fixture
def tiny_spec(tiny):
    """tiny_spec(folder, base=None, **top_level_keys): write folder/sweep.yaml, a sweep of seconds-long trials.

    ``base`` updates the spec's base (Pendulum-v1 and the smaller tiny fields).
    """

    def write(folder: Path, base: dict[str, Any] | None = None, **over: Any) -> dict[str, Any]:
        fields = {"env": "Pendulum-v1", **tiny(**SMALLER, num_test_episodes=1, max_ep_len=40), **(base or {})}
        return write_spec(folder, fields, over)

    return write


def write_spec(folder: Path, base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    import yaml

    base["hidden_sizes"] = list(base["hidden_sizes"])
    spec = {
        "out": "out",
        "base": base,
        "runtime": {"backend": "stacked"},
        "grid": {"variant": ["qc-sane", "sac"], "seed": [0, 1]},
        "studies": {"evaluate": {"episodes": 1}},
        "retries": 1,
    }
    spec.update(over)
    (folder / "sweep.yaml").write_text(yaml.safe_dump(spec))
    return spec
