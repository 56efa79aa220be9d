"""Many runs at once: find a sweep's runs, group them by (environment, variant), aggregate over seeds.

A run is any folder under the sweep with ``config.json`` and ``metrics.csv``. In a sweep's
layout (``env/variant[/field=value...]/seed<N>``) its group is the path between the
environment and the seed; elsewhere, the folder's name without its ``-seed<N>`` tail.

Statistics over seeds (``n`` runs of one group): mean and the sample standard deviation
(ddof 1, :func:`sample_std`; none for one run);
the 95% interval of the mean by the percentile bootstrap (from 3 runs up); the interquartile mean (IQM:
the mean of the middle 50% of runs, Agarwal et al. 2021's robust aggregate), reported from 4 runs
up, with its bootstrap interval from 5 runs up; with 4 runs the percentile bootstrap of an IQM
spans the range of the runs, so the range is reported and called the range; the
probability of improvement P(X > Y) of one group over another (Agarwal et al. 2021: over
every pair of runs, ties count half) with an interval that resamples each group's runs and
the exact two-sided permutation p of the null "both groups' runs come from one distribution"
(every relabelling of the pooled runs; its statistic is |P(X > Y) - 1/2|, which orders the
relabellings as the Mann-Whitney U does: :data:`PERMUTATION_STATISTIC`; with 4 runs against 4
the smallest p is 2/70 = 0.029, so a P of 1.00 says no more than that); Holm's step-down
correction (:func:`holm`) across the comparisons a write-up names as primary.

Metrics: ``heldout`` (``eval_return_heldout``, the selected agent on reset seeds no agent was
selected on: the default for comparing variants) or ``published`` (``eval_return_selected``,
the best of the n agents' means on the episodes that selected it: the paper's curves; it is
optimistic, the more so the more agents), or any other column of ``metrics.csv``.
"""

from __future__ import annotations

import json
import math
import re
from collections import defaultdict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from qcsane import rundir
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
MIN_IQM_INTERVAL_RUNS = 5
"""Below this the IQM's percentile-bootstrap interval is the range of the runs: reported as the range."""
EXACT_PERMUTATIONS = 200_000
"""Relabellings enumerated exactly up to this many; above, a Monte-Carlo estimate from as many."""


@dataclass(frozen=True)
class Run:
    """One training run found under a sweep directory."""

    path: Path
    env: str
    group: str
    """variant[/field=value...]: what the seeds of a curve share."""
    seed: int
    rows: tuple[dict[str, Any], ...]
    commits: tuple[str, ...] = ()
    """The source commits the run trained on (where it began, and its last checkpoint's, if kept)."""
    cpu_kind: str = "unrecorded"
    """The CPU and vector units that trained it (config.json's ``hardware``; 'unrecorded' before runs kept it)."""


def find_runs(root: str | Path) -> list[Run]:
    """Every run under ``root`` that has finished at least one epoch, in path order."""
    root = Path(root)
    if not root.is_dir():
        raise StudyError(f"no sweep directory at {root}")
    runs = []
    for metrics in sorted(root.rglob(rundir.METRICS)):
        folder = metrics.parent
        info_file = folder / rundir.CONFIG
        rows = read_csv(metrics)
        if not info_file.exists() or not rows:
            continue
        info = json.loads(info_file.read_text())
        parts = folder.relative_to(root).parts
        if len(parts) >= 3 and re.fullmatch(r"seed\d+", parts[-1]):
            group = "/".join(parts[1:-1])
        else:
            group = re.sub(r"-seed\d+$", "", folder.name)
        typed = tuple({k: parse_number(v) for k, v in r.items()} for r in rows)
        seed = int(info["config"]["seed"])
        runs.append(Run(folder, info["env"]["env_id"], group, seed, typed, _commits(folder, info), cpu_kind(info)))
    if not runs:
        raise StudyError(f"no runs (config.json with metrics.csv) under {root}")
    return runs


def as_of(runs: list[Run], step: int) -> tuple[list[Run], list[Run]]:
    """Each run as it stood at ``step``: its rows up to that step, so that every "final" of a report is the
    test round at ``step`` (the 50,000-step result of a 100,000-step study); apart, the runs with no test round
    at ``step`` (not there yet, or testing at other steps), which a report at ``step`` leaves out."""
    at, missing = [], []
    for run in runs:
        rows = tuple(r for r in run.rows if int(r["step"]) <= step)
        if rows and int(rows[-1]["step"]) == step:
            at.append(replace(run, rows=rows))
        else:
            missing.append(run)
    return at, missing


def _commits(folder: Path, info: dict[str, Any]) -> tuple[str, ...]:
    """config.json's commit (training began there) and the last checkpoint's (a resume may be later)."""
    found = [info.get("git_commit")]
    try:
        found.append(json.loads((folder / rundir.POINTER).read_text()).get("git_commit"))
    except (OSError, ValueError, AttributeError):
        pass  # the small files of a finished study keep no checkpoint
    return tuple(dict.fromkeys(c for c in found if isinstance(c, str) and c))


def cpu_kind(info: dict[str, Any]) -> str:
    """'CPU model (vector units)' of a run's config.json, the kind that decides its kernels' rounding."""
    hw = info.get("hardware")
    if not isinstance(hw, dict):
        return "unrecorded"
    return f"{hw.get('cpu')} ({', '.join(hw.get('flags', [])) or 'no AVX2'})"


def parse_number(value: str) -> Any:
    """A CSV cell as a float where it is one, else the text."""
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
PERMUTATION_STATISTIC = "|P(X > Y) - 1/2| (the Mann-Whitney U's ordering)"
"""What :func:`permutation_p` measures each relabelling by: the report prints it beside every p."""
SIGN_FLIP_STATISTIC = "|mean of the paired differences|"
"""What :func:`sign_flip_p` measures each sign assignment by."""


def sample_std(values: Any, axis: int = 0) -> Any:
    """The sample standard deviation (ddof 1) over ``axis``: NaN for fewer than two values (no spread to state)."""
    x = np.asarray(values, dtype=float)
    if x.shape[axis] < 2:
        return np.full(np.delete(x.shape, axis), np.nan) if x.ndim > 1 else float("nan")
    out = x.std(axis=axis, ddof=1)
    return float(out) if np.ndim(out) == 0 else out


def holm(ps: list[float]) -> list[float]:
    """Holm's step-down adjusted p values, in the order given: the i-th smallest p times (m - i + 1), made
    monotone and capped at 1; rejecting where the adjusted p is below alpha holds the family-wise error at alpha."""
    order = sorted(range(len(ps)), key=lambda i: ps[i])
    adjusted, running = [float("nan")] * len(ps), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(ps) - rank) * ps[i]))
        adjusted[i] = running
    return adjusted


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


def permutation_p(x: np.ndarray, y: np.ndarray, seed: int = 0) -> float:
    """Two-sided permutation p of P(X > Y): the share of relabellings of the pooled runs whose
    P(X' > Y') is at least as far from 1/2 as the observed one (exact when there are at most
    EXACT_PERMUTATIONS relabellings, else a Monte-Carlo estimate counting the observed labelling)."""
    import itertools
    from math import comb

    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if not len(x) or not len(y):
        return float("nan")
    pooled, n = np.concatenate([x, y]), len(x)
    observed = abs(probability_of_improvement(x, y) - 0.5) - 1e-12
    if comb(len(pooled), n) <= EXACT_PERMUTATIONS:
        picks: Any = (list(c) for c in itertools.combinations(range(len(pooled)), n))
        count = total = 0
    else:
        rng = np.random.default_rng(seed)
        picks = (rng.permutation(len(pooled))[:n] for _ in range(EXACT_PERMUTATIONS))
        count = total = 1  # the observed labelling is one of them (Phipson and Smyth 2010)
    for pick in picks:
        mask = np.zeros(len(pooled), dtype=bool)
        mask[pick] = True
        count += abs(probability_of_improvement(pooled[mask], pooled[~mask]) - 0.5) >= observed
        total += 1
    return count / total


def p_text(p: float) -> str:
    """A p value as the report prints it: three decimals, and below 0.001 two significant digits (2 / 2^12 is
    4.9e-04, not 0.000: an exact p is never printed as zero)."""
    return f"{p:.3f}" if not p < 0.001 else f"{p:.1e}"


def sign_flip_p(differences: np.ndarray, seed: int = 0) -> float:
    """Two-sided p of a zero mean in a paired design (the paired permutation test): the share of the 2^m
    sign assignments of the m paired differences whose mean is at least as far from 0 as the observed
    one. Under no difference each pair's two runs are exchangeable, so each sign is a coin flip; m
    differences all of one sign give p = 2 / 2^m, the smallest there is (exact up to EXACT_PERMUTATIONS
    assignments, else a Monte-Carlo estimate counting the observed one)."""
    import itertools

    d = np.asarray(differences, dtype=float)
    if not len(d):
        return float("nan")
    observed = abs(d.mean()) * (1 - 1e-12)
    if 2 ** len(d) <= EXACT_PERMUTATIONS:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=len(d))))
        return float((np.abs((signs * d).mean(1)) >= observed).mean())
    signs = np.random.default_rng(seed).choice((1.0, -1.0), size=(EXACT_PERMUTATIONS, len(d)))
    return float((1 + (np.abs((signs * d).mean(1)) >= observed).sum()) / (EXACT_PERMUTATIONS + 1))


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


def improvement(finals: Any, base: Any) -> tuple[str, dict[str, float]]:
    """'P [95% CI], p = ...' of X over Y (every pair of runs; the interval from MIN_CI_RUNS runs each, the exact
    permutation p), and the same as CSV fields; NaN where Y has no runs."""
    x, y = np.array(finals), np.array(base)
    poi = probability_of_improvement(x, y) if len(y) else math.nan
    low, high = improvement_interval(x, y) if len(y) else (math.nan, math.nan)
    p = permutation_p(x, y) if len(y) else math.nan
    interval = f" ({len(x)} x {len(y)} runs: no interval)" if math.isnan(low) else f" [{low:.2f}, {high:.2f}]"
    return f"{poi:.2f}{interval}, p = {p_text(p)}", {"poi": poi, "poi_low": low, "poi_high": high, "poi_p": p}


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
    """Mean, sample std (ddof 1), 95% bootstrap interval of the mean, IQM and its interval (NaN below MIN_IQM_RUNS).

    ``iqm_interval`` says what ``iqm_low``/``iqm_high`` are: ``bootstrap`` (from
    MIN_IQM_INTERVAL_RUNS runs), ``range`` (the runs' min and max, below that) or ``none``.
    """
    x = np.asarray(values, dtype=float)
    out: dict[str, Any] = {"n": len(x), "mean": float(x.mean()), "std": sample_std(x)}
    out["ci_low"], out["ci_high"] = (float(v) for v in bootstrap_interval(x, np.mean))
    out["iqm"] = out["iqm_low"] = out["iqm_high"] = float("nan")
    out["iqm_interval"] = "none"
    if len(x) >= MIN_IQM_INTERVAL_RUNS:
        out["iqm"] = iqm(x)
        out["iqm_low"], out["iqm_high"] = (float(v) for v in bootstrap_interval(x, iqm))
        out["iqm_interval"] = "bootstrap"
    elif len(x) >= MIN_IQM_RUNS:
        out.update(iqm=iqm(x), iqm_low=float(x.min()), iqm_high=float(x.max()), iqm_interval="range")
    return out


# ---------------------------------------------------------------------- curves
def curves(runs: list[Run], metric: str = HELDOUT) -> list[dict[str, Any]]:
    """One row per (env, group, step): mean, sample std (ddof 1) and the 95% bootstrap interval over the seeds."""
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
                    "std": sample_std(values[:, i]),
                    "ci_low": float(low[i]),
                    "ci_high": float(high[i]),
                }
            )
    return rows
