"""Algorithm 1, plainly: the reference QC_SANE trains on its own (``qcsane reference --env ...``).

In the style of CleanRL's single-file scripts, top to bottom as the paper's Algorithm 1:
act (random for the first ``start_steps`` steps, then the selected agent's sampled action),
store the transition and feed the observation normaliser, update every ``update_every``
steps, and at the end of every epoch test every agent, follow the winner, test the winner
on held-out reset seeds, and write a row of ``metrics.csv``. It uses the package for the
hyper-parameters (:class:`~qcsane.config.Config`), the environment (:func:`~qcsane.envs.make_env`:
time limits, rescaled asymmetric actions) and the seed streams (:mod:`qcsane.seeds`), the
reproducibility contract; every formula it computes is its own.

Given the same initial weights and torch generator state, it computes the function of
``qcsane train --backend stacked`` (``tests/test_reference.py`` runs both in float64 and
compares their metrics).
"""

from __future__ import annotations

import csv
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from qcsane.config import Config
from qcsane.envs import make_env, space_spec
from qcsane.reference.update import ReferenceQCSANE
from qcsane.seeds import SeedStream, derive_seed, heldout_seeds, test_seeds


class Normalizer:
    """The running observation statistics: blocks of ``every`` observations merged with Chan's formula.

    Statistics in float64 with a prior count of float32's eps; z = clip((o - mean) / sqrt(var + 1e-8), +-clip)
    in float32 (the published code computes the same in float32 with float32's eps: docs/results.md).
    """

    def __init__(self, obs_dim: int, every: int, clip: float) -> None:
        self.mean, self.var = np.zeros(obs_dim), np.ones(obs_dim)
        self.count, self.every, self.clip = float(np.finfo(np.float32).eps), every, clip
        self.block: list[np.ndarray] = []

    def observe(self, obs: np.ndarray) -> None:
        self.block.append(np.asarray(obs, dtype=np.float64))
        if len(self.block) == self.every:
            block, self.block = np.array(self.block), []
            n, b_mean, b_var = len(block), block.mean(0), block.var(0)
            total = self.count + n
            delta = b_mean - self.mean
            m2 = self.var * self.count + b_var * n + delta**2 * self.count * n / total
            self.mean, self.var, self.count = self.mean + delta * n / total, m2 / total, total

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        z = (np.asarray(obs, dtype=np.float64) - self.mean) / np.sqrt(self.var + 1e-8)
        return np.clip(z, -self.clip, self.clip).astype(np.float32)


def run_episode(ref: ReferenceQCSANE, env: Any, norm: Normalizer, agent: int, seed: int, dtype: torch.dtype) -> float:
    """One deterministic test episode of ``agent``; its return."""
    obs, _ = env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        a = ref.act(torch.as_tensor(norm(obs[None]), dtype=dtype), agent, deterministic=True)[0].numpy()
        obs, reward, terminated, truncated, _ = env.step(a)
        total, done = total + float(reward), bool(terminated or truncated)
    return total


def train(
    env_id: str,
    config: Config,
    total_steps: int | None = None,
    run_dir: str | Path | None = None,
    dtype: torch.dtype = torch.float32,
    ref: ReferenceQCSANE | None = None,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """Run Algorithm 1 for ``total_steps`` (default: the config's); returns the metrics rows (and writes them).

    ``ref`` starts from given networks (weights and torch generator as they are); by default
    the networks are initialised here after ``torch.manual_seed(config.seed)``.
    """
    c = config
    total = total_steps or c.total_steps
    env = make_env(env_id, c.max_ep_len)
    test_env = make_env(env_id, c.max_ep_len)
    raw = space_spec(make_env(env_id, rescale=False), env_id)  # the env's own box: act_limit is its bound
    obs_dim, act_dim = raw.obs_dim, raw.act_dim
    if ref is None:
        torch.manual_seed(c.seed)
        bound = raw.act_limit
        limit: Any = float(bound[0]) if np.all(bound == bound[0]) else torch.tensor(bound, dtype=dtype)
        ref = ReferenceQCSANE(obs_dim, act_dim, limit, c, dtype)
    env.action_space.seed(c.seed)
    sample_rng = np.random.default_rng(c.seed)
    np.random.seed(c.seed)
    random.seed(c.seed)
    norm = Normalizer(obs_dim, c.norm_update_every, c.obs_clip)
    buf = {
        "obs": np.zeros((c.replay_size, obs_dim), np.float32),
        "act": np.zeros((c.replay_size, act_dim), np.float32),
        "rew": np.zeros(c.replay_size, np.float32),
        "next_obs": np.zeros((c.replay_size, obs_dim), np.float32),
        "done": np.zeros(c.replay_size, np.float32),
    }
    ptr = size = 0
    episode, ep_ret, ep_len = 0, 0.0, 0
    obs, _ = env.reset(seed=derive_seed(c.seed, SeedStream.TRAIN_EPISODE, episode))
    rows: list[dict[str, Any]] = []
    sums: dict[str, float] = {}
    updates, train_returns, start = 0, [], time.perf_counter()
    for t in range(total):
        # act: random at first, then the selected agent's sampled action
        if t <= c.start_steps:
            a = env.action_space.sample()
        else:
            a = ref.act(torch.as_tensor(norm(obs[None]), dtype=dtype), ref.selected, deterministic=False)[0].numpy()
        next_obs, reward, terminated, truncated, _ = env.step(a)
        # store (s, a, r, s', d): d is the terminal flag alone, never on the max_ep_len-th step
        d = bool(terminated) and ep_len + 1 != c.max_ep_len
        for key, value in (("obs", obs), ("act", a), ("rew", reward), ("next_obs", next_obs), ("done", d)):
            buf[key][ptr] = value
        norm.observe(obs)
        ptr, size = (ptr + 1) % c.replay_size, min(size + 1, c.replay_size)
        ep_ret, ep_len, obs = ep_ret + float(reward), ep_len + 1, next_obs
        if terminated or truncated:
            train_returns.append(ep_ret)
            episode, ep_ret, ep_len = episode + 1, 0.0, 0
            obs, _ = env.reset(seed=derive_seed(c.seed, SeedStream.TRAIN_EPISODE, episode))
        # update every update_every steps, update_every times
        if t >= c.update_after and t % c.update_every == 0:
            for _ in range(c.update_every):
                idx = sample_rng.integers(0, size, size=c.batch_size)
                batch = {k: buf[k][idx] for k in ("act", "rew", "done")}
                batch.update(obs=norm(buf["obs"][idx]), next_obs=norm(buf["next_obs"][idx]))
                b = {k: torch.as_tensor(v, dtype=dtype) for k, v in batch.items()}
                noise = {
                    "next": torch.randn(1, c.batch_size, act_dim, dtype=dtype),
                    "pi": torch.randn(c.n_agents, c.batch_size, act_dim, dtype=dtype),
                }
                for k, v in ref.update(b, noise).items():
                    sums[k] = sums.get(k, 0.0) + float(v)
            updates += c.update_every
        # end of an epoch: test every agent, follow the winner, test it on held-out seeds
        if (t + 1) % c.steps_per_epoch == 0 or t + 1 == total:
            epoch = t // c.steps_per_epoch
            seeds = test_seeds(c.seed, epoch, c.num_test_episodes)
            returns = [
                np.mean([run_episode(ref, test_env, norm, i, s, dtype) for s in seeds]) for i in range(c.n_agents)
            ]
            ref.selected = int(np.argmax(returns))
            held_out = heldout_seeds(c.seed, epoch, c.num_test_episodes)
            row: dict[str, Any] = {"step": t + 1, "epoch": epoch, "time_s": round(time.perf_counter() - start, 3)}
            row.update({f"eval_return_agent{i}": float(r) for i, r in enumerate(returns)})
            row["eval_return_selected"] = float(returns[ref.selected])
            row["eval_return_heldout"] = float(
                np.mean([run_episode(ref, test_env, norm, ref.selected, s, dtype) for s in held_out])
            )
            row["selected_agent"] = ref.selected
            row["train_episode_return"] = float(np.mean(train_returns)) if train_returns else float("nan")
            row["updates"] = updates
            row.update({k: v / max(updates, 1) for k, v in sums.items()})
            rows.append(row)
            sums, updates, train_returns = {}, 0, []
            if run_dir is not None:
                _write_rows(Path(run_dir) / "metrics.csv", rows)
            if progress:
                shown = " ".join(f"{r:.1f}" for r in returns)
                print(f"epoch {epoch} step {t + 1}: test returns [{shown}], selected {ref.selected}")
    return rows


def _write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[-1]))
        writer.writeheader()
        writer.writerows(rows)
