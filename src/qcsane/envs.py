"""Gymnasium environments: ids, instances and factories; space checks; the facts the networks need.

Anything a user may pass as an environment (:data:`EnvLike`) becomes an
:class:`EnvSource`: it gives the training environment and fresh copies for the test
episodes, so an env instance keeps its wrappers and an unregistered class works.
"""

from __future__ import annotations

import copy
import importlib
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from qcsane.errors import EnvError

EnvLike = str | gym.Env | Callable[[], gym.Env]
"""A registered id, an environment instance (wrappers kept) or a function that makes one."""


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

    def env_affine(self) -> tuple[np.ndarray, np.ndarray]:
        """(offset, scale) with env action = clip(offset + scale * policy action, low, high).

        Symmetric box: (0, 1), the policy acts in it already. Asymmetric: the policy acts in
        [-1, 1], mapped affinely onto [low, high] (what Gymnasium's RescaleAction does for training).
        """
        if self.symmetric:
            return np.zeros(self.act_dim), np.ones(self.act_dim)
        low, high = np.asarray(self.act_low, dtype=np.float64), np.asarray(self.act_high, dtype=np.float64)
        return (high + low) / 2, (high - low) / 2

    def to_env_units(self, action: np.ndarray) -> np.ndarray:
        """An action of the policy's space in the environment's own box (:meth:`env_affine`)."""
        if self.symmetric:
            return action
        offset, scale = self.env_affine()
        env = np.clip(offset + scale * np.asarray(action, dtype=np.float64), self.act_low, self.act_high)
        return env.astype(np.asarray(action).dtype)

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


def registered_spec(env_id: str) -> gym.envs.registration.EnvSpec:
    """The registry entry ``gym.make(env_id)`` will use, importing the module of a ``module:Name-v0`` id first.

    An id without a version resolves to its latest version, as ``gym.make`` does. A module that
    cannot be imported, or an id that is not registered, is an :class:`EnvError` naming it.
    """
    from gymnasium.envs.registration import find_highest_version, get_env_id, parse_env_id

    module, name = env_id.split(":", 1) if ":" in env_id else (None, env_id)
    if module is not None:
        try:
            importlib.import_module(module)
        except ImportError as exc:
            raise EnvError(
                f"cannot import {module!r}, the module of environment {env_id!r} ({exc}); "
                "is it installed, or on PYTHONPATH?"
            ) from None
    spec = gym.registry.get(name)
    if spec is None:
        try:
            ns, base, version = parse_env_id(name)
        except gym.error.Error as exc:
            raise EnvError(f"{env_id!r} is not a Gymnasium id: {exc}") from None
        latest = find_highest_version(ns, base) if version is None else None
        spec = gym.registry.get(get_env_id(ns, base, latest)) if latest is not None else None
    if spec is None:
        hint = f" (does {module} register it?)" if module else ""
        raise EnvError(f"{env_id!r} is not a registered Gymnasium id{hint}")
    return spec


def episode_limit(env_id: str, max_ep_len: int | None) -> int | None:
    """The episode length: the environment's registered limit, capped by ``max_ep_len``.

    As in the published loop, which ends an episode at ``max_ep_len`` steps or at the
    environment's own time limit, whichever comes first (Reacher: 50, Walker2d: 1000). The
    limit is the one registered for the id ``gym.make`` resolves (its module imported first).
    """
    registered = registered_spec(env_id).max_episode_steps
    if registered is None:
        return max_ep_len
    return registered if max_ep_len is None else min(registered, max_ep_len)


def control_period(env_id: str) -> float | None:
    """Seconds of simulated time between two actions (MuJoCo's ``dt``: Hopper 0.008), None where the env has none
    (or no registered id: a custom instance)."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = gym.make(env_id)
    except Exception:  # noqa: BLE001 - unregistered or unmakeable here: the period is not known
        return None
    try:
        dt = getattr(env.unwrapped, "dt", None)
        return float(dt) if isinstance(dt, (int, float)) and dt > 0 else None
    finally:
        env.close()


def checked_observation(obs: Any, spec: SpaceSpec, when: str) -> np.ndarray:
    """``obs`` as a float array of the shape ``spec`` promises, or an EnvError naming the env, expected and got
    (an environment that breaks its own observation space, e.g. a wrapper that drops a dimension)."""
    try:
        array = np.asarray(obs, dtype=np.float64)
    except (TypeError, ValueError):
        raise EnvError(
            f"{spec.env_id} returned a non-numeric observation {when}: expected {spec.obs_dim} numbers, "
            f"got {type(obs).__name__}"
        ) from None
    if array.shape != (spec.obs_dim,):
        raise EnvError(
            f"{spec.env_id} returned an observation of shape {array.shape} {when}: expected ({spec.obs_dim},)"
        )
    return array


def _rescaled(env: gym.Env, spec: SpaceSpec) -> gym.Env:
    if spec.symmetric:
        return env
    # An asymmetric box is mapped affinely onto [-1, 1], where the tanh policy lives.
    return gym.wrappers.RescaleAction(env, np.float32(-1.0), np.float32(1.0))


def make_env(env_id: str, max_episode_steps: int | None = None, rescale: bool = True, **kwargs: Any) -> gym.Env:
    """gym.make with a clear error for unknown ids and (``rescale``) asymmetric action bounds mapped to [-1, 1].

    ``max_episode_steps`` caps the registered time limit (it never extends it).
    """
    limit = episode_limit(env_id, max_episode_steps)
    _quiet_known_mujoco_warning()
    try:
        env = gym.make(env_id, max_episode_steps=limit, **kwargs)
    except (gym.error.Error, ImportError) as exc:  # unknown id, missing extra, bad version
        raise EnvError(f"cannot make environment {env_id!r}: {exc}") from exc
    spec = space_spec(env, env_id)
    return _rescaled(env, spec) if rescale else env


KNOWN_MUJOCO_WARNINGS = ("compiler attribute 'settotalmass' is deprecated",)
"""MuJoCo warnings about Gymnasium's own model files (HalfCheetah's XML sets settotalmass), not about the
user's: MuJoCo >= 3.3 prints them on stderr every time such an environment is made (24 times for a sweep's
checks), burying what matters. Other warnings are printed as MuJoCo prints them."""


def _quiet_known_mujoco_warning() -> None:
    """Drop :data:`KNOWN_MUJOCO_WARNINGS`, once per process, only where nobody installed a warning handler."""
    try:
        import mujoco
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is not None:
        return  # the user's (or ours, already): never replace it

    def warn(message: str) -> None:
        if not message.startswith(KNOWN_MUJOCO_WARNINGS):
            print(f"WARNING: {message}", file=sys.stderr)

    mujoco.set_mju_user_warning(warn)


def prepare_env(env: gym.Env, max_episode_steps: int | None = None) -> gym.Env:
    """A user's environment made ready like :func:`make_env`: spaces checked, episodes capped, actions rescaled.

    The cap is a TimeLimit outside the user's wrappers, so an own, shorter limit still ends
    episodes first.
    """
    spec = space_spec(env)
    if max_episode_steps is not None:
        env = gym.wrappers.TimeLimit(env, max_episode_steps)
    return _rescaled(env, spec)


def check_env_id(env_id: str) -> SpaceSpec:
    """Make the environment once to validate its id and spaces (its own, before any rescale) before anything starts."""
    env = make_env(env_id, rescale=False)
    try:
        return space_spec(env, env_id)
    finally:
        env.close()


class EnvSource:
    """Where environments come from: an id, a user's instance or a factory.

    :meth:`train_env` is the environment Algorithm 1 steps (for an instance: that instance,
    wrappers and all); :meth:`test_env` makes a fresh copy for a test episode (``eval_env``
    when given, else from the id or factory, else a deep copy of the instance taken before
    training touched it).
    """

    def __init__(self, env: EnvLike, eval_env: EnvLike | None = None) -> None:
        self.env_id: str | None = env if isinstance(env, str) else None
        self._instance: gym.Env | None = None
        self._factory: Callable[[], gym.Env] | None = None
        self._pristine: gym.Env | None = None
        if isinstance(env, gym.Env):
            self._instance = env
            self.spec = space_spec(env)
            if eval_env is None:
                try:
                    self._pristine = copy.deepcopy(env)
                except Exception as exc:  # noqa: BLE001 - any reason a copy cannot be made
                    raise EnvError(
                        f"{self.spec.env_id}: cannot copy this environment instance for the test episodes ({exc}); "
                        "pass a factory (a function returning a new env) or eval_env="
                    ) from exc
        elif isinstance(env, str):
            self.spec = check_env_id(env)
        elif callable(env):
            self._factory = env
            probe = self._call_factory()
            self.spec = space_spec(probe)
            probe.close()
        else:
            raise EnvError(f"an environment must be an id, a gymnasium.Env or a function returning one; got {env!r}")
        self._eval = None if eval_env is None else EnvSource(eval_env)
        if self._eval is not None:
            other = self._eval.spec
            if (other.obs_dim, other.act_dim, other.act_high) != (
                self.spec.obs_dim,
                self.spec.act_dim,
                self.spec.act_high,
            ):
                raise EnvError(f"eval_env {other.env_id} has other spaces than {self.spec.env_id}")

    @property
    def name(self) -> str:
        return self.spec.env_id

    def _call_factory(self) -> gym.Env:
        assert self._factory is not None
        env = self._factory()
        if not isinstance(env, gym.Env):
            raise EnvError(f"the environment factory returned {type(env).__name__}, not a gymnasium.Env")
        return env

    def _make(self, max_episode_steps: int | None) -> gym.Env:
        if self.env_id is not None:
            return make_env(self.env_id, max_episode_steps=max_episode_steps)
        if self._factory is not None:
            return prepare_env(self._call_factory(), max_episode_steps)
        assert self._pristine is not None
        return prepare_env(copy.deepcopy(self._pristine), max_episode_steps)

    def train_env(self, max_episode_steps: int | None = None) -> gym.Env:
        """The environment to train on."""
        if self._instance is not None:
            return prepare_env(self._instance, max_episode_steps)
        return self._make(max_episode_steps)

    def test_env(self, max_episode_steps: int | None = None) -> gym.Env:
        """A fresh environment for test episodes."""
        if self._eval is not None:
            return self._eval.test_env(max_episode_steps)
        return self._make(max_episode_steps)


def env_source(env: EnvLike | EnvSource) -> EnvSource:
    """``env`` as an :class:`EnvSource`."""
    return env if isinstance(env, EnvSource) else EnvSource(env)


def spec_of(env: EnvLike | EnvSource) -> SpaceSpec:
    """The spaces of an id, instance, factory or source (an id is made once to check it)."""
    if isinstance(env, EnvSource):
        return env.spec
    if isinstance(env, str):
        return check_env_id(env)
    if isinstance(env, gym.Env):
        return space_spec(env)
    return EnvSource(env).spec
