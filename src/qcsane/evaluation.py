"""Deterministic test episodes, batched: one policy forward per step for every running episode.

An evaluation is a list of *episodes*, each given by (agent, reset seed, optional
observation corruption). :func:`run_episodes` runs them all side by side;
:func:`run_episodes_sequential` is the definition it must reproduce, one episode at a time.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from qcsane.envs import EnvLike, EnvSource, checked_observation, env_source
from qcsane.model import Model
from qcsane.seeds import SeedStream, derive_seed, heldout_seeds, test_seeds

# An observation corruption: (raw obs of one env, that episode's noise generator) -> obs.
Corruption = Callable[[np.ndarray, np.random.Generator], np.ndarray]
# Sees every step of every episode: (episode index, network input z, action, reward, terminated, truncated).
StepObserver = Callable[[int, np.ndarray, np.ndarray, float, bool, bool], None]


@dataclass(frozen=True)
class Episode:
    """One test episode: which agent acts, the reset seed, and an optional sensor fault or actuator noise.

    ``space`` says where the corruption applies: 'raw' (the sensor reading, before the
    normaliser) or 'normalized' (the network's input, after normalisation and clipping).
    ``action_noise``: the standard deviation of Gaussian noise added to every action, a
    fraction of the action bound, the noisy action clipped to the bound (drawn after the
    corruption's draws, from the same generator).
    """

    agent: int
    seed: int
    corruption: Corruption | None = None
    noise_seed: int = 0
    space: str = "raw"
    action_noise: float = 0.0


def epoch_test_episodes(n_agents: int, num_episodes: int, run_seed: int, epoch: int) -> list[Episode]:
    """The end-of-epoch test: every agent plays the same num_episodes seeds (common random numbers)."""
    return [Episode(i, s) for i in range(n_agents) for s in test_seeds(run_seed, epoch, num_episodes)]


def heldout_test_episodes(agent: int, num_episodes: int, run_seed: int, epoch: int) -> list[Episode]:
    """After selection, the selected ``agent`` on num_episodes reset seeds that no agent was selected on."""
    return [Episode(agent, s) for s in heldout_seeds(run_seed, epoch, num_episodes)]


def evaluation_episodes(n_agents: int, num_episodes: int, seed: int) -> list[Episode]:
    """``qcsane evaluate``'s episodes: every agent plays the same num_episodes seeds."""
    seeds = [derive_seed(seed, SeedStream.EVALUATE, j) for j in range(num_episodes)]
    return [Episode(i, s) for i in range(n_agents) for s in seeds]


def evaluate_agents(
    model: Model, env: EnvLike | EnvSource, num_episodes: int, seed: int = 0, observer: StepObserver | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``qcsane evaluate``: returns and lengths of every agent, shaped [n_agents, num_episodes].

    Episode ``agent * num_episodes + k`` of the batch (what ``observer`` sees) is agent ``agent``'s k-th.
    """
    n = model.config.n_agents
    episodes = evaluation_episodes(n, num_episodes, seed)
    returns, lengths = run_episodes(model, env, episodes, model.config.max_ep_len, observer=observer)
    return returns.reshape(n, num_episodes), lengths.reshape(n, num_episodes)


def run_episodes(
    model: Model,
    env: EnvLike | EnvSource,
    episodes: Sequence[Episode],
    max_ep_len: int,
    envs: list[gym.Env] | None = None,
    observer: StepObserver | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Returns and lengths of ``episodes``, all run together with batched deterministic actions.

    At each step the active episodes are grouped by agent into an [n, k, obs] block (k the
    largest group, padded), so the whole ensemble acts in one stacked forward pass.
    ``env`` gives fresh environments (:meth:`EnvSource.test_env`); ``envs`` may supply
    reusable ones instead (at least len(episodes)). ``observer`` sees every step (e.g. to
    record the trajectories the critics' bias is measured on).
    """
    count = len(episodes)
    own = envs is None
    if envs is None:
        source = env_source(env)
        envs = [source.test_env(max_ep_len) for _ in range(count)]
    n_agents = model.config.n_agents
    obs_dim = model.spec.obs_dim
    rngs = [np.random.default_rng(ep.noise_seed) for ep in episodes]
    obs = np.zeros((count, obs_dim))
    for k, ep in enumerate(episodes):
        first = checked_observation(envs[k].reset(seed=ep.seed)[0], model.spec, "at reset")
        obs[k] = _observe(first, ep, rngs[k])
    returns, lengths = np.zeros(count), np.zeros(count, dtype=np.int64)
    active = np.ones(count, dtype=bool)
    agents = np.array([ep.agent for ep in episodes])
    post_norm = {k for k, ep in enumerate(episodes) if ep.space == "normalized" and ep.corruption is not None}
    try:
        while active.any():
            idx = [int(i) for i in np.flatnonzero(active)]
            z = model.normalizer.normalize(obs[idx])
            if post_norm:  # corruptions of the network input, after the normaliser
                _corrupt(z, idx, episodes, rngs, post_norm)
            actions = _batched_actions(model, z, agents[idx], n_agents)
            for row, (a, j) in enumerate(zip(actions, idx)):
                a = _actuate(a, episodes[j], rngs[j], model)
                o, reward, terminated, truncated, _ = envs[j].step(a)
                if observer is not None:
                    observer(j, z[row], a, float(reward), bool(terminated), bool(truncated))
                returns[j] += float(reward)
                lengths[j] += 1
                if terminated or truncated:
                    active[j] = False
                else:
                    o = checked_observation(o, model.spec, f"at step {lengths[j]} of a test episode")
                    obs[j] = _observe(o, episodes[j], rngs[j])
    finally:
        if own:
            for e in envs:
                e.close()
    return returns, lengths


def _corrupt(
    z: np.ndarray, idx: list[int], episodes: Sequence[Episode], rngs: list[np.random.Generator], post_norm: set[int]
) -> None:
    """Corrupt the rows of z in place (row r is episode idx[r]); the episodes that share a corruption with a
    ``batch(rows, rngs)`` method (an attack) are corrupted together in one call, each with its own stream."""
    shared: dict[int, list[int]] = {}
    for row, j in enumerate(idx):
        corruption = episodes[j].corruption
        if j not in post_norm or corruption is None:
            continue
        if hasattr(corruption, "batch"):
            shared.setdefault(id(corruption), []).append(row)
        else:
            z[row] = corruption(z[row], rngs[j])
    for rows in shared.values():
        corruption = episodes[idx[rows[0]]].corruption
        z[rows] = corruption.batch(z[rows], [rngs[idx[r]] for r in rows])  # type: ignore[union-attr]


def _observe(raw: np.ndarray, ep: Episode, rng: np.random.Generator) -> np.ndarray:
    return raw if ep.corruption is None or ep.space != "raw" else ep.corruption(raw, rng)


def _actuate(action: np.ndarray, ep: Episode, rng: np.random.Generator, model: Model) -> np.ndarray:
    """The action the environment receives: the policy's, plus the episode's actuator noise (if any)."""
    if ep.action_noise == 0:
        return action
    limit = model.spec.act_limit.astype(np.float64)
    noisy = action + ep.action_noise * limit * rng.standard_normal(action.shape)
    return np.clip(noisy, -limit, limit).astype(action.dtype)


def _batched_actions(model: Model, obs_norm: np.ndarray, agents: np.ndarray, n_agents: int) -> np.ndarray:
    """Deterministic actions for rows of obs_norm, row r acted on by agent agents[r]."""
    if n_agents == 1 or np.all(agents == agents[0]):
        return model.act(obs_norm, deterministic=True, agent=int(agents[0]))
    groups = [np.flatnonzero(agents == i) for i in range(n_agents)]
    width = max(len(g) for g in groups)
    block = np.zeros((n_agents, width, obs_norm.shape[1]), dtype=obs_norm.dtype)
    for i, g in enumerate(groups):
        block[i, : len(g)] = obs_norm[g]
    acts = model.act_all(block, deterministic=True)
    out = np.empty((len(agents), acts.shape[-1]), dtype=acts.dtype)
    for i, g in enumerate(groups):
        out[g] = acts[i, : len(g)]
    return out


def run_episodes_sequential(
    model: Model, env: EnvLike | EnvSource, episodes: Sequence[Episode], max_ep_len: int
) -> tuple[np.ndarray, np.ndarray]:
    """The definition: each episode alone, one observation per forward pass."""
    test_env = env_source(env).test_env(max_ep_len)
    returns, lengths = np.zeros(len(episodes)), np.zeros(len(episodes), dtype=np.int64)
    try:
        for k, ep in enumerate(episodes):
            rng = np.random.default_rng(ep.noise_seed)
            o = _observe(test_env.reset(seed=ep.seed)[0], ep, rng)
            while True:
                z = model.normalizer.normalize(o[None])
                if ep.space == "normalized" and ep.corruption is not None:
                    z[0] = ep.corruption(z[0], rng)
                a = _actuate(model.act(z, deterministic=True, agent=ep.agent)[0], ep, rng, model)
                o, r, terminated, truncated, _ = test_env.step(a)
                returns[k] += r
                lengths[k] += 1
                if terminated or truncated:
                    break
                o = _observe(o, ep, rng)
    finally:
        test_env.close()
    return returns, lengths
