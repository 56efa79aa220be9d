"""The robustness study (Fig. 5): Gaussian noise in one observation dimension at a time; its computation.

This module says what a grid is (its cells, their episodes and seeds, its settings), what its
result means (the summary, the share kept, the heatmap's matrix) and how a committed grid is read;
:mod:`qcsane.studies.paper.robustness_run` runs one (worker pool, incremental cache, run lock) and
:mod:`qcsane.studies.paper.robustness_figures` draws it (the paper's table, the heatmap).

Every cell (dimension, sigma) is evaluated over seeds x episodes of deterministic
episodes; all of them, and the clean baseline, run as one batch of environments with one
policy forward per step, split over worker processes (one per core). The grid is
incremental: finished chunks of episodes are appended to ``robustness_partial.jsonl`` as
they finish (fsynced; a line a crash cut short is removed before the next append), so an
interrupted grid (Ctrl-C, a crash, a sweep's retry) reruns only the missing episodes; the
partial file is removed once the grid's files are written.

A grid runs under the output folder's run lock (one writer: a second ``qcsane robustness``
or a sweep's study on the same run is refused), and ``robustness.json``, written last, is
the grid's commit record: its settings and its summary in one file, so a crash between
files never pairs a new summary with old settings (readers take the summary from it).
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qcsane.errors import StudyError
from qcsane.evaluation import Episode
from qcsane.files import (
    read_csv,
)
from qcsane.seeds import SeedStream, derive_seed
from qcsane.studies import defaults
from qcsane.studies.paper.noise import GaussianSensorNoise
from qcsane.studies.paper.noise import SensorNoise as SensorNoise  # its documented home is this module

CLEAN = -1  # the "dimension" of the clean baseline rows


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
        raise StudyError(f"dims must be 'all' or comma-separated integers, got {spec!r}") from exc
    bad = [d for d in dims if not 0 <= d < obs_dim]
    if bad or not dims:
        raise StudyError(f"unknown observation dimension(s) {bad or spec}: the model has dimensions 0..{obs_dim - 1}")
    return dims


def grid_cells(dims: Sequence[int], sigmas: Sequence[float], seeds: int, episodes: int) -> list[Cell]:
    """The clean baseline (dim = -1, sigma = 0) followed by every (dim, sigma) cell."""
    if any(s < 0 for s in sigmas):
        raise StudyError(f"sigmas must be >= 0, got {list(sigmas)}")
    if seeds < 1 or episodes < 1:
        raise StudyError("seeds and episodes must be at least 1")
    cells = [Cell(CLEAN, 0.0, s, e) for s in range(seeds) for e in range(episodes)]
    cells += [Cell(d, float(sig), s, e) for d in dims for sig in sigmas for s in range(seeds) for e in range(episodes)]
    return cells


def cell_episode(cell: Cell, agent: int, noise_space: str) -> Episode:
    """Reset seed from (seed, episode) alone, so every cell sees the same starts as the baseline."""
    corruption = None if cell.dim == CLEAN else GaussianSensorNoise(cell.dim, cell.sigma)
    noise_seed = derive_seed(
        cell.seed, SeedStream.ROBUSTNESS_NOISE, cell.episode, cell.dim + 1, round(cell.sigma * 1e6)
    )
    reset_seed = derive_seed(cell.seed, SeedStream.ROBUSTNESS_RESET, cell.episode)
    return Episode(agent, reset_seed, corruption, noise_seed, noise_space)


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """(agent, dim, sigma) -> mean and std of the episode returns."""
    groups: dict[tuple[int, int, float], list[float]] = defaultdict(list)
    for r in rows:
        groups[(int(r["agent"]), int(r["dim"]), float(r["sigma"]))].append(float(r["return"]))
    return [
        {"agent": a, "dim": d, "sigma": s, "mean": float(np.mean(v)), "std": float(np.std(v)), "n": len(v)}
        for (a, d, s), v in sorted(groups.items())
    ]


def kept(noisy: Any, clean: Any) -> float:
    """The share of the clean return kept under noise: mean of noisy / clean (NaN if a clean return is <= 0).

    The one definition behind "kept" in ``qcsane report`` and ``qcsane compare``; a share is
    undefined where the clean return is not positive.
    """
    noisy, clean = np.asarray(noisy, dtype=float), np.asarray(clean, dtype=float)
    if (clean <= 0).any():
        return float("nan")
    return float(np.mean(noisy / clean))


def heatmap_matrix(summary: list[dict[str, Any]], sigmas: Sequence[float], agent: int) -> tuple[list[int], np.ndarray]:
    """Dimensions and a [dims, sigmas] matrix of mean returns for one agent."""
    cells = {(r["dim"], r["sigma"]): r["mean"] for r in summary if r["agent"] == agent}
    dims = sorted({k[0] for k in cells if k[0] != CLEAN})
    return dims, np.array([[cells[(d, float(s))] for s in sigmas] for d in dims])


# ---------------------------------------------------------------------------- the study
def grid_params(**settings: Any) -> dict[str, Any]:
    """The settings of one robustness grid (what a cached grid is recognised by): the defaults, updated."""
    unknown = sorted(set(settings) - set(defaults.ROBUSTNESS))
    if unknown:
        raise StudyError(f"unknown robustness setting(s) {', '.join(unknown)}; known: {', '.join(defaults.ROBUSTNESS)}")
    out = {**defaults.ROBUSTNESS, **{k: v for k, v in settings.items() if v is not None}}
    out["sigmas"] = [float(s) for s in out["sigmas"]]
    return out


def read_meta(folder: str | Path) -> dict[str, Any] | None:
    """A folder's committed grid (``robustness.json``: settings, model, summary), or None."""
    try:
        return dict(json.loads((Path(folder) / "robustness.json").read_text()))
    except (OSError, ValueError):
        return None


def read_summary(folder: str | Path) -> list[dict[str, Any]]:
    """The committed summary of a folder's grid, typed as :func:`summarize` returns it.

    From ``robustness.json``, which holds it with its settings; grids written by older
    versions have it in ``robustness_summary.csv`` alone.
    """
    meta = read_meta(folder)
    if meta is not None and "summary" in meta:
        rows = meta["summary"]
    else:
        rows = read_csv(Path(folder) / "robustness_summary.csv")
    return [{k: (float(v) if k in ("sigma", "mean", "std") else int(v)) for k, v in r.items()} for r in rows]
