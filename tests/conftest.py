"""Shared fixtures: small configs and random batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from qcsane.envs import SpaceSpec

torch.set_num_threads(1)

WALKER = SpaceSpec("Walker2d-v5", 17, 6, (-1.0,) * 6, (1.0,) * 6)


def random_batch(spec: SpaceSpec, batch_size: int = 32, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.standard_normal((batch_size, spec.obs_dim)).clip(-3, 3).astype(np.float32),
        "act": rng.uniform(-1, 1, (batch_size, spec.act_dim)).astype(np.float32),
        "rew": rng.standard_normal(batch_size).astype(np.float32),
        "next_obs": rng.standard_normal((batch_size, spec.obs_dim)).clip(-3, 3).astype(np.float32),
        "done": (rng.random(batch_size) < 0.1).astype(np.float32),
    }


@pytest.fixture
def walker_spec() -> SpaceSpec:
    return WALKER
