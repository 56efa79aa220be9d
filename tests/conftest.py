"""Shared fixtures: small configs and random batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from qcsane import bench
from qcsane.envs import SpaceSpec

torch.set_num_threads(1)

WALKER = SpaceSpec("Walker2d-v5", 17, 6, (-1.0,) * 6, (1.0,) * 6)


def random_batch(spec: SpaceSpec, batch_size: int = 32, seed: int = 0) -> dict[str, np.ndarray]:
    return bench.random_batch(spec, batch_size, seed, done_fraction=0.1)


@pytest.fixture
def walker_spec() -> SpaceSpec:
    return WALKER
