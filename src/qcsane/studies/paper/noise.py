"""Gaussian noise in one observation dimension: the robustness study's corruption (Fig. 5), and the same
noise as a Gymnasium wrapper for users' own evaluations (re-exported by :mod:`qcsane.studies.paper.robustness`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from qcsane.errors import StudyError
from qcsane.seeds import SeedStream, derive_seed


@dataclass(frozen=True)
class GaussianSensorNoise:
    """Adds N(0, sigma^2) to observation dimension ``dim`` (a picklable corruption)."""

    dim: int
    sigma: float

    def __call__(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        out = np.array(obs, dtype=np.float64, copy=True)
        out[self.dim] += rng.normal(0.0, self.sigma)
        return out


class SensorNoise(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Gymnasium wrapper: Gaussian noise of std ``sigma`` on observation dimension ``dim``.

    The noise stream is its own generator, seeded by ``seed`` (and re-seeded by
    ``reset(seed=...)`` when one is given), so it does not disturb the environment's.
    Its arguments are recorded in the env's spec, so ``gym.make(env.spec)`` rebuilds the
    noisy environment (Gymnasium's wrapper convention).
    """

    def __init__(self, env: gym.Env, dim: int, sigma: float, seed: int | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, dim=dim, sigma=sigma, seed=seed)
        gym.ObservationWrapper.__init__(self, env)
        shape = env.observation_space.shape
        if shape is None or len(shape) != 1 or not 0 <= dim < shape[0]:
            raise StudyError(f"dim must be in [0, {shape[0] if shape else 0}), got {dim}")
        if sigma < 0:
            raise StudyError(f"sigma must be >= 0, got {sigma}")
        self.noise = GaussianSensorNoise(dim, float(sigma))
        self.rng = np.random.default_rng(seed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(derive_seed(seed, SeedStream.ROBUSTNESS_NOISE))
        return super().reset(seed=seed, options=options)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return self.noise(observation, self.rng).astype(observation.dtype)
