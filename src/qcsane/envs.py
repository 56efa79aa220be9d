"""Gymnasium environments: creation, space checks and the facts the networks need."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np


class EnvError(ValueError):
    """An environment cannot be used (unknown id, unsupported spaces)."""


@dataclass(frozen=True)
class SpaceSpec:
    """What a model needs to know of an environment; saved with every model."""

    env_id: str
    obs_dim: int
    act_dim: int
    act_low: tuple[float, ...]
    act_high: tuple[float, ...]

    @property
    def symmetric(self) -> bool:
        return all(lo == -hi for lo, hi in zip(self.act_low, self.act_high))

    @property
    def act_limit(self) -> np.ndarray:
        """Per-dimension bound of the actor's tanh output (published: act_limit = high)."""
        return np.asarray(self.act_high if self.symmetric else (1.0,) * self.act_dim, dtype=np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {
            "env_id": self.env_id,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "act_low": list(self.act_low),
            "act_high": list(self.act_high),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SpaceSpec:
        return cls(d["env_id"], int(d["obs_dim"]), int(d["act_dim"]), tuple(d["act_low"]), tuple(d["act_high"]))


def space_spec(env: gym.Env, env_id: str | None = None) -> SpaceSpec:
    """Check that ``env`` has flat Box spaces with a bounded action space; describe them."""
    name = env_id or (env.spec.id if env.spec is not None else type(env.unwrapped).__name__)
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise EnvError(f"{name}: observation space must be a 1-D Box, got {obs_space}")
    if not isinstance(act_space, gym.spaces.Box) or len(act_space.shape) != 1:
        raise EnvError(f"{name}: action space must be a 1-D Box (continuous control), got {act_space}")
    if not (np.all(np.isfinite(act_space.low)) and np.all(np.isfinite(act_space.high))):
        raise EnvError(f"{name}: action space must be bounded, got low={act_space.low} high={act_space.high}")
    return SpaceSpec(
        name,
        int(obs_space.shape[0]),
        int(act_space.shape[0]),
        tuple(float(x) for x in act_space.low),
        tuple(float(x) for x in act_space.high),
    )


def episode_limit(env_id: str, max_ep_len: int | None) -> int | None:
    """The episode length: the environment's registered limit, capped by ``max_ep_len``.

    As in the published loop, which ends an episode at ``max_ep_len`` steps or at the
    environment's own time limit, whichever comes first (Reacher: 50, Walker2d: 1000).
    """
    try:
        registered = gym.spec(env_id).max_episode_steps
    except gym.error.Error:
        registered = None
    if registered is None:
        return max_ep_len
    return registered if max_ep_len is None else min(registered, max_ep_len)


def make_env(env_id: str, max_episode_steps: int | None = None, **kwargs: Any) -> gym.Env:
    """gym.make with a clear error for unknown ids and a rescale for asymmetric action bounds.

    ``max_episode_steps`` caps the registered time limit (it never extends it).
    """
    try:
        env = gym.make(env_id, max_episode_steps=episode_limit(env_id, max_episode_steps), **kwargs)
    except gym.error.Error as exc:  # unknown id, missing extra, bad version
        raise EnvError(f"cannot make environment {env_id!r}: {exc}") from exc
    spec = space_spec(env, env_id)
    if not spec.symmetric:
        # An asymmetric box is mapped affinely onto [-1, 1], where the tanh policy lives.
        env = gym.wrappers.RescaleAction(env, np.float32(-1.0), np.float32(1.0))
    return env


def check_env_id(env_id: str) -> SpaceSpec:
    """Make the environment once to validate its id and spaces before anything starts."""
    env = make_env(env_id)
    try:
        return space_spec(env, env_id)
    finally:
        env.close()
