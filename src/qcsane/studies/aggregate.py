"""Many runs at once: find a sweep's runs, group them by (environment, variant), aggregate over seeds.

A run is any folder under the sweep with ``config.json`` and ``metrics.csv``. In a sweep's
layout (``env/variant[/field=value...]/seed<N>``) its group is the path between the
environment and the seed; elsewhere, the folder's name without its ``-seed<N>`` tail.

Statistics over seeds (``n`` runs of one group): mean and (population) standard deviation;
the 95% interval of the mean by the percentile bootstrap (from 3 runs up); the interquartile mean (IQM:
the mean of the middle 50% of runs, Agarwal et al. 2021's robust aggregate) with its
bootstrap interval, reported only from 4 runs up (below that it is the plain mean); the
probability of improvement P(X > Y) of one group over another (Agarwal et al. 2021: over
every pair of runs, ties count half) with an interval that resamples each group's runs.

Metrics: ``heldout`` (``eval_return_heldout``, the selected agent on reset seeds no agent was
selected on: the default for comparing variants) or ``published`` (``eval_return_selected``,
the best of the n agents' means on the episodes that selected it: the paper's curves; it is
optimistic, the more so the more agents), or any other column of ``metrics.csv``.
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qcsane.errors import StudyError
from qcsane.files import read_csv

BOOTSTRAP_REPS = 2000
HELDOUT, PUBLISHED = "eval_return_heldout", "eval_return_selected"
METRICS = {"heldout": HELDOUT, "published": PUBLISHED}
"""Short names of the two test returns."""
METRIC_LABELS = {
    HELDOUT: "held-out test return (selected agent, unseen reset seeds)",
    PUBLISHED: "published test return (best agent on its selection episodes)",
}


def metric_column(name: str) -> str:
    """``heldout`` / ``published`` -> their column; any other name is a column itself."""
    return METRICS.get(name, name)


def metric_label(column: str) -> str:
    return METRIC_LABELS.get(column, column)


MIN_CI_RUNS = 3
MIN_IQM_RUNS = 4


@dataclass(frozen=True)
class Run:
    """One training run found under a sweep directory."""

    path: Path
    env: str
    group: str
    """variant[/field=value...]: what the seeds of a curve share."""
    seed: int
    rows: tuple[dict[str, Any], ...]


def find_runs(root: str | Path) -> list[Run]:
    """Every run under ``root`` that has finished at least one epoch, in path order."""
    root = Path(root)
    if not root.is_dir():
        raise StudyError(f"no sweep directory at {root}")
    runs = []
    for metrics in sorted(root.rglob("metrics.csv")):
        folder = metrics.parent
        info_file = folder / "config.json"
        rows = read_csv(metrics)
        if not info_file.exists() or not rows:
            continue
        info = json.loads(info_file.read_text())
        parts = folder.relative_to(root).parts
        if len(parts) >= 3 and re.fullmatch(r"seed\d+", parts[-1]):
            group = "/".join(parts[1:-1])
        else:
            group = re.sub(r"-seed\d+$", "", folder.name)
        typed = tuple({k: _number(v) for k, v in r.items()} for r in rows)
        runs.append(Run(folder, info["env"]["env_id"], group, int(info["config"]["seed"]), typed))
    if not runs:
        raise StudyError(f"no runs (config.json with metrics.csv) under {root}")
    return runs


def _number(value: str) -> Any:
    try:
        return float(value)
    except ValueError:
        return value


def grouped(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    """(env, group) -> its runs, in first-seen order."""
    out: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for r in runs:
        out[(r.env, r.group)].append(r)
    return dict(out)


# ---------------------------------------------------------------------- statistics
def bootstrap_interval(values: np.ndarray, statistic, seed: int = 0, level: float = 0.95) -> tuple[Any, Any]:
    """Percentile-bootstrap interval of ``statistic`` over the runs in ``values`` (axis 0)."""
    values = np.asarray(values, dtype=float)
    if len(values) < MIN_CI_RUNS:  # two values resample to their own min and max: no interval
        nan = np.full(values.shape[1:], np.nan) if values.ndim > 1 else float("nan")
        return nan, nan
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(values), size=(BOOTSTRAP_REPS, len(values)))
    stats = np.array([statistic(values[p]) for p in picks])
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(stats, [tail, 100 - tail], axis=0)
    return low, high


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the runs between the 25th and 75th percentile (25% trimmed each side).

    As scipy.stats.trim_mean(values, 0.25): int(0.25 n) runs cut from each end of the sorted values.
    """
    x = np.sort(np.asarray(values, dtype=float), axis=0)
    cut = int(0.25 * len(x))
    return float(x[cut : len(x) - cut].mean())


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) over every pair of a run of X and a run of Y; a tie counts one half."""
    x, y = np.asarray(x, dtype=float)[:, None], np.asarray(y, dtype=float)[None, :]
    return float(((x > y) + 0.5 * (x == y)).mean())


def improvement_interval(x: np.ndarray, y: np.ndarray, seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """Percentile-bootstrap interval of P(X > Y), resampling the runs of X and of Y independently."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if min(len(x), len(y)) < MIN_CI_RUNS:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    stats = [
        probability_of_improvement(x[rng.integers(0, len(x), len(x))], y[rng.integers(0, len(y), len(y))])
        for _ in range(BOOTSTRAP_REPS)
    ]
    tail = (1 - level) / 2 * 100
    low, high = np.percentile(stats, [tail, 100 - tail])
    return float(low), float(high)


def first_step_reaching(run: Run, metric: str, target: float) -> float:
    """The first logged step whose ``metric`` is at least ``target`` (NaN if none)."""
    return next((float(r["step"]) for r in run.rows if float(r[metric]) >= target), float("nan"))


def require_metric(runs: list[Run], metric: str) -> None:
    """Refuse a metric some run does not log, naming the run (and the way out for older runs)."""
    for run in runs:
        if metric not in run.rows[0]:
            hint = (
                f"; runs made before the held-out return existed log only the published one: use {PUBLISHED}"
                if metric == HELDOUT
                else ""
            )
            raise StudyError(f"metric {metric!r} is not a column of {run.path / 'metrics.csv'}{hint}")


def summary(values: list[float]) -> dict[str, float]:
    """Mean, std, 95% bootstrap interval of the mean, IQM and its interval (NaN below MIN_IQM_RUNS)."""
    x = np.asarray(values, dtype=float)
    out = {"n": len(x), "mean": float(x.mean()), "std": float(x.std())}
    out["ci_low"], out["ci_high"] = (float(v) for v in bootstrap_interval(x, np.mean))
    if len(x) >= MIN_IQM_RUNS:
        out["iqm"] = iqm(x)
        out["iqm_low"], out["iqm_high"] = (float(v) for v in bootstrap_interval(x, iqm))
    else:
        out["iqm"] = out["iqm_low"] = out["iqm_high"] = float("nan")
    return out


# ---------------------------------------------------------------------- curves
def curves(runs: list[Run], metric: str = HELDOUT) -> list[dict[str, Any]]:
    """One row per (env, group, step): mean, std and the 95% bootstrap interval over the seeds."""
    require_metric(runs, metric)
    rows = []
    for (env, group), members in grouped(runs).items():
        n = min(len(m.rows) for m in members)  # seeds still running: their common prefix
        steps = [m.rows[i]["step"] for i in range(n) for m in members[:1]]
        values = np.array([[float(m.rows[i][metric]) for i in range(n)] for m in members])  # [seeds, steps]
        low, high = bootstrap_interval(values, lambda v: v.mean(0))
        for i, step in enumerate(steps):
            rows.append(
                {
                    "env": env,
                    "variant": group,
                    "step": int(step),
                    "seeds": len(members),
                    "mean": float(values[:, i].mean()),
                    "std": float(values[:, i].std()),
                    "ci_low": float(low[i]),
                    "ci_high": float(high[i]),
                }
            )
    return rows
