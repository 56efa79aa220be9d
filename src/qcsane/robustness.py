"""The robustness study (Fig. 5): Gaussian noise in one observation dimension at a time.

Every cell (dimension, sigma) is evaluated over seeds x episodes of deterministic
episodes; all of them, and the clean baseline, run as one batch of environments with one
policy forward per step, split over worker processes (one per core).
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from qcsane.evaluation import Episode, episode_seed, run_episodes

DEFAULT_SIGMAS = (1.0, 0.8, 0.6, 0.4, 0.2)
CLEAN = -1  # the "dimension" of the clean baseline rows


@dataclass(frozen=True)
class GaussianSensorNoise:
    """Adds N(0, sigma^2) to observation dimension ``dim`` (a picklable corruption)."""

    dim: int
    sigma: float

    def __call__(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        out = np.array(obs, dtype=np.float64, copy=True)
        out[self.dim] += rng.normal(0.0, self.sigma)
        return out


class SensorNoise(gym.ObservationWrapper):
    """Gymnasium wrapper: Gaussian noise of std ``sigma`` on observation dimension ``dim``.

    The noise stream is its own generator, seeded by ``seed`` (and re-seeded by
    ``reset(seed=...)`` when one is given), so it does not disturb the environment's.
    """

    def __init__(self, env: gym.Env, dim: int, sigma: float, seed: int | None = None) -> None:
        super().__init__(env)
        shape = env.observation_space.shape
        if shape is None or len(shape) != 1 or not 0 <= dim < shape[0]:
            raise ValueError(f"dim must be in [0, {shape[0] if shape else 0}), got {dim}")
        if sigma < 0:
            raise ValueError(f"sigma must be >= 0, got {sigma}")
        self.noise = GaussianSensorNoise(dim, float(sigma))
        self.rng = np.random.default_rng(seed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(episode_seed(seed, 4))
        return super().reset(seed=seed, options=options)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return self.noise(observation, self.rng).astype(observation.dtype)


@dataclass(frozen=True)
class Cell:
    """One episode of the grid: where the noise goes and which seeds."""

    dim: int
    sigma: float
    seed: int
    episode: int


def parse_dims(spec: str, obs_dim: int) -> list[int]:
    """'all' or a comma list like '0,3,5'; refuses dimensions outside the observation."""
    if spec == "all":
        return list(range(obs_dim))
    try:
        dims = [int(x) for x in spec.split(",") if x.strip() != ""]
    except ValueError as exc:
        raise ValueError(f"--dims must be 'all' or comma-separated integers, got {spec!r}") from exc
    bad = [d for d in dims if not 0 <= d < obs_dim]
    if bad or not dims:
        raise ValueError(f"unknown observation dimension(s) {bad or spec}: the model has dimensions 0..{obs_dim - 1}")
    return dims


def grid_cells(dims: Sequence[int], sigmas: Sequence[float], seeds: int, episodes: int) -> list[Cell]:
    """The clean baseline (dim = -1, sigma = 0) followed by every (dim, sigma) cell."""
    if any(s < 0 for s in sigmas):
        raise ValueError(f"sigmas must be >= 0, got {list(sigmas)}")
    if seeds < 1 or episodes < 1:
        raise ValueError("--seeds and --episodes must be at least 1")
    cells = [Cell(CLEAN, 0.0, s, e) for s in range(seeds) for e in range(episodes)]
    cells += [Cell(d, float(sig), s, e) for d in dims for sig in sigmas for s in range(seeds) for e in range(episodes)]
    return cells


def cell_episode(cell: Cell, agent: int, noise_space: str) -> Episode:
    """Reset seed from (seed, episode) alone, so every cell sees the same starts as the baseline."""
    corruption = None if cell.dim == CLEAN else GaussianSensorNoise(cell.dim, cell.sigma)
    noise_seed = episode_seed(cell.seed, 4, cell.episode, cell.dim + 1, int(round(cell.sigma * 1e6)))
    return Episode(agent, episode_seed(cell.seed, 3, cell.episode), corruption, noise_seed, noise_space)


# ---------------------------------------------------------------------------- running
_WORKER: dict[str, Any] = {}


def _worker_init(model_path: str, device: str) -> None:
    import torch

    from qcsane.agent import QCSANE

    torch.set_num_threads(1)
    _WORKER["agent"] = QCSANE.load(model_path, device=device)


def _worker_run(job: tuple[str, list[Episode], int]) -> tuple[np.ndarray, np.ndarray]:
    env_id, episodes, max_ep_len = job
    return run_episodes(_WORKER["agent"], env_id, episodes, max_ep_len)


def run_grid(
    model_path: str | Path,
    episodes: list[Episode],
    workers: int | None = None,
    chunks_per_worker: int = 4,
    progress: Callable[[int], None] | None = None,
    device: str = "cpu",
) -> tuple[np.ndarray, np.ndarray]:
    """Returns and lengths of ``episodes`` for the model at ``model_path``, over worker processes."""
    from qcsane.agent import QCSANE

    agent = QCSANE.load(model_path, device=device)
    env_id, max_ep_len = agent.env_id, agent.config.max_ep_len
    workers = max(1, min(workers or os.cpu_count() or 1, len(episodes)))
    if workers == 1:
        out = run_episodes(agent, env_id, episodes, max_ep_len)
        if progress:
            progress(len(episodes))
        return out
    n_chunks = min(len(episodes), workers * chunks_per_worker)
    bounds = np.linspace(0, len(episodes), n_chunks + 1).astype(int)
    jobs = [(env_id, episodes[a:b], max_ep_len) for a, b in zip(bounds[:-1], bounds[1:])]
    returns, lengths = np.zeros(len(episodes)), np.zeros(len(episodes), dtype=np.int64)
    ctx = mp.get_context("spawn")  # no torch state shared with a forked parent
    with ctx.Pool(workers, initializer=_worker_init, initargs=(str(model_path), device)) as pool:
        for (a, b), (r, ln) in zip(zip(bounds[:-1], bounds[1:]), pool.imap(_worker_run, jobs)):
            returns[a:b], lengths[a:b] = r, ln
            if progress:
                progress(b - a)
    return returns, lengths


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """(agent, dim, sigma) -> mean and std of the episode returns."""
    groups: dict[tuple[int, int, float], list[float]] = defaultdict(list)
    for r in rows:
        groups[(int(r["agent"]), int(r["dim"]), float(r["sigma"]))].append(float(r["return"]))
    return [
        {"agent": a, "dim": d, "sigma": s, "mean": float(np.mean(v)), "std": float(np.std(v)), "n": len(v)}
        for (a, d, s), v in sorted(groups.items())
    ]


def markdown_table(summary: list[dict[str, Any]], sigmas: Sequence[float], agent: int) -> str:
    """The paper's layout: one row per dimension, one '(mean, std)' cell per sigma."""
    cells = {(r["dim"], r["sigma"]): r for r in summary if r["agent"] == agent}
    lines = ["| dim | " + " | ".join(f"sigma={s:g}" for s in sigmas) + " |", "|---" * (len(sigmas) + 1) + "|"]
    clean = cells.get((CLEAN, 0.0))
    if clean:
        lines.append("| clean | " + " | ".join(f"({clean['mean']:.1f}, {clean['std']:.1f})" for _ in sigmas) + " |")
    for d in sorted({k[0] for k in cells if k[0] != CLEAN}):
        row = [f"({cells[(d, s)]['mean']:.1f}, {cells[(d, s)]['std']:.1f})" for s in sigmas]
        lines.append(f"| {d} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def heatmap_matrix(summary: list[dict[str, Any]], sigmas: Sequence[float], agent: int) -> tuple[list[int], np.ndarray]:
    """Dimensions and a [dims, sigmas] matrix of mean returns for one agent."""
    cells = {(r["dim"], r["sigma"]): r["mean"] for r in summary if r["agent"] == agent}
    dims = sorted({k[0] for k in cells if k[0] != CLEAN})
    return dims, np.array([[cells[(d, float(s))] for s in sigmas] for d in dims])
