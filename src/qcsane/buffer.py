"""Replay buffer, and the running observation normaliser (owned by the model, which acts with it).

A note on fidelity: the published code keeps these statistics and normalises in float32 with
float32's eps (1.2e-7) under the square root; here they are float64 with eps = 1e-8. The two
agree closely except for a dimension of tiny variance (std 1e-4: outputs differ by up to 1.6
before clipping). qcsane keeps float64, the more accurate; the reference implementation
follows it, so the equality tests compare like with like.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import torch


def z_score(obs: Any, mean: Any, scale: Any, clip: float) -> Any:
    """clip((obs - mean) / scale, -clip, clip), for NumPy arrays and torch tensors alike (the ONNX graph's too)."""
    z = (obs - mean) / scale
    return z.clamp(-clip, clip) if isinstance(z, torch.Tensor) else np.clip(z, -clip, clip)


class RunningNormalizer:
    """Running mean/variance of observations, refreshed every ``update_every`` stored observations.

    The update merges each block of observations with the parallel-variance formula
    (Chan et al.), as the published code does; the prior count is float32 eps, so the
    statistics are those of the stored blocks up to a relative 1e-9 (float64: see the module's note).
    """

    def __init__(self, obs_dim: int, update_every: int = 50, clip: float = 3.0, eps: float = 1e-8) -> None:
        self.update_every, self.clip, self.eps = update_every, clip, eps
        self.mean = np.zeros(obs_dim, dtype=np.float64)
        self.var = np.ones(obs_dim, dtype=np.float64)
        self.count = float(np.finfo(np.float32).eps)
        self._block = np.zeros((update_every, obs_dim), dtype=np.float64)
        self._filled = 0

    def observe(self, obs: np.ndarray) -> None:
        """Add one observation; every ``update_every`` of them update the statistics."""
        self._block[self._filled] = obs
        self._filled += 1
        if self._filled == self.update_every:
            self._filled = 0
            b_mean, b_var, b_n = self._block.mean(0), self._block.var(0), self.update_every
            total = self.count + b_n
            delta = b_mean - self.mean
            m2 = self.var * self.count + b_var * b_n + delta**2 * self.count * b_n / total
            self.mean = self.mean + delta * (b_n / total)
            self.var = m2 / total
            self.count = total

    @property
    def scale(self) -> np.ndarray:
        """sqrt(var + eps): what an observation is divided by."""
        return np.sqrt(self.var + self.eps)

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """clip((obs - mean) / sqrt(var + eps), -clip, clip), float32."""
        return z_score(np.asarray(obs, dtype=np.float64), self.mean, self.scale, self.clip).astype(np.float32)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {
            "mean": self.mean.copy(),
            "var": self.var.copy(),
            "count": np.array(self.count),
            "block": self._block.copy(),
            "filled": np.array(self._filled),
        }

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        self.mean, self.var = np.array(state["mean"], dtype=np.float64), np.array(state["var"], dtype=np.float64)
        self.count, self._filled = float(state["count"]), int(state["filled"])
        self._block = np.array(state["block"], dtype=np.float64)


class ReplayBuffer:
    """Fixed-capacity ring buffer of (s, a, r, s', d); samples come back normalised by ``normalizer``.

    ``d`` is the terminal flag only: a time-limit truncation is stored with d = 0. The
    normaliser is the model's (it acts with the statistics it learns from); the buffer feeds
    it every stored observation, and it is saved with the model, not with the buffer.
    """

    FIELDS = ("obs", "act", "rew", "next_obs", "done")

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, normalizer: RunningNormalizer) -> None:
        self.capacity, self.ptr, self.size = capacity, 0, 0
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.act = np.zeros((capacity, act_dim), dtype=np.float32)
        self.rew = np.zeros(capacity, dtype=np.float32)
        self.done = np.zeros(capacity, dtype=np.float32)
        self.normalizer = normalizer

    def __len__(self) -> int:
        return self.size

    def store(self, obs: np.ndarray, act: np.ndarray, rew: float, next_obs: np.ndarray, done: bool) -> None:
        """Store one transition (raw observations) and feed the normaliser with ``obs``."""
        i = self.ptr
        self.obs[i], self.act[i], self.rew[i], self.next_obs[i], self.done[i] = obs, act, rew, next_obs, done
        self.normalizer.observe(obs)
        self.ptr = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """A uniformly sampled batch with normalised observations."""
        if self.size == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self.size, size=batch_size)
        norm = self.normalizer.normalize
        return {
            "obs": norm(self.obs[idx]),
            "act": self.act[idx],
            "rew": self.rew[idx],
            "next_obs": norm(self.next_obs[idx]),
            "done": self.done[idx],
        }

    def save(self, fh: BinaryIO) -> None:
        """Write the filled part as .npz to a binary file (the caller makes it durable)."""
        n = self.size
        arrays = {k: getattr(self, k)[:n] for k in self.FIELDS}
        np.savez(fh, ptr=np.array(self.ptr), capacity=np.array(self.capacity), **arrays)

    def load(self, path: str | Path) -> None:
        """Restore what :meth:`save` wrote into this (same-shaped) buffer."""
        with np.load(path) as data:
            if int(data["capacity"]) != self.capacity or data["obs"].shape[1:] != self.obs.shape[1:]:
                raise ValueError(f"replay buffer in {path} does not match this buffer's capacity or shapes")
            n = data["obs"].shape[0]
            for k in self.FIELDS:
                getattr(self, k)[:n] = data[k]
            self.size, self.ptr = n, int(data["ptr"])
