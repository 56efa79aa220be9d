"""Shared fixtures: small configs, random batches, the Walker2d spaces. Tiers: ``-m "not slow"`` is the fast one."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch

from qcsane import bench
from qcsane.envs import SpaceSpec
from qcsane.runtime import Runtime

torch.set_num_threads(1)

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
