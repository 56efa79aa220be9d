"""Shared fixtures: small configs and random batches."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from qcsane import bench
from qcsane.envs import SpaceSpec

torch.set_num_threads(1)

WALKER = SpaceSpec("Walker2d-v5", 17, 6, (-1.0,) * 6, (1.0,) * 6)


def random_batch(spec: SpaceSpec, batch_size: int = 32, seed: int = 0) -> dict[str, np.ndarray]:
    return bench.random_batch(spec, batch_size, seed, done_fraction=0.1)


def tiny_training(**overrides: Any) -> dict[str, Any]:
    """Config fields of a training run that takes seconds (a few hundred steps, tiny networks)."""
    base: dict[str, Any] = dict(
        hidden_sizes=(24, 24),
        steps_per_epoch=150,
        start_steps=100,
        update_after=100,
        update_every=25,
        batch_size=32,
        replay_size=1000,
        num_test_episodes=2,
        max_ep_len=200,
        device="cpu",
        compile=False,
    )
    return {**base, **overrides}


@pytest.fixture
def walker_spec() -> SpaceSpec:
    return WALKER
