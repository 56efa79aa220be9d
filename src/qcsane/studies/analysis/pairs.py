"""The report's pairs: variant A against variant B, seed by seed (``qcsane report --pair A:B``).

A pair of variants that differ in one thing isolates it: the critic loss is ``qc-sane:qc-sane-mse`` and
``popsan-quantile:popsan`` (quantile against MSE, in two architectures). Per pair and environment the
section gives the final ``metric`` of A minus that of B for each seed both have at the same step, how many of those
seeds A ends higher, and the paired permutation p of a zero mean difference
(:func:`~qcsane.studies.analysis.aggregate.sign_flip_p`), beside the unpaired P(A > B) with its permutation p.
With several pairs, a last row takes every (pair, seed) difference together: the question "does this
factor move the return, whatever the architecture", each difference counted as one exchangeable pair.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from qcsane.errors import StudyError
from qcsane.studies.analysis.aggregate import (
    PERMUTATION_STATISTIC,
    SIGN_FLIP_STATISTIC,
    Run,
    grouped,
    improvement,
    p_text,
    sign_flip_p,
)
from qcsane.studies.figures.tables import markdown_table

HEADER = [
    "env",
    "A against B",
    "seeds paired",
    "final A − B, per seed",
    "A ends higher (seeds)",
    "mean A − B",
    "paired permutation p (sign flips)",
    "P(final A > final B) [95% CI], permutation p (all runs)",
]


def parse_pair(text: str) -> tuple[str, str]:
    """``"A:B"`` -> ``("A", "B")``; anything else is refused, saying what a pair looks like."""
    a, sep, b = text.partition(":")
    if not sep or not a or not b or ":" in b or a == b:
        raise StudyError(f"a pair is two different variants as A:B (e.g. qc-sane:qc-sane-mse), got {text!r}")
    return a, b


def paired_finals(a: list[Run], b: list[Run], metric: str) -> dict[int, tuple[float, float]]:
    """seed -> (final of A, final of B), for the seeds both variants have at the same last step (a run
    still training is not paired with a finished one)."""
    final_a = {r.seed: (r.rows[-1]["step"], float(r.rows[-1][metric])) for r in a}
    final_b = {r.seed: (r.rows[-1]["step"], float(r.rows[-1][metric])) for r in b}
    both = sorted(s for s in final_a.keys() & final_b.keys() if final_a[s][0] == final_b[s][0])
    return {s: (final_a[s][1], final_b[s][1]) for s in both}


def _row(env: str, name: str, diffs: list[float], unpaired: str) -> list[Any]:
    d = np.array(diffs)
    return [
        env,
        name,
        len(d),
        ", ".join(f"{x:+.1f}" for x in d),
        f"{int((d > 0).sum())} of {len(d)}",
        f"{d.mean():+.1f}",
        p_text(sign_flip_p(d)),
        unpaired,
    ]


def pairs_section(runs: list[Run], metric: str, pairs: list[tuple[str, str]]) -> tuple[str, list[dict[str, Any]]]:
    """Markdown (a table per sweep, a row per (env, pair), then the pooled row) and the CSV rows."""
    groups = grouped(runs)
    variants = sorted({g for _, g in groups})
    for a, b in pairs:
        for v in (a, b):
            if v not in variants:
                raise StudyError(f"pair {a}:{b}: {v!r} is not a variant of this sweep ({', '.join(variants)})")
    rows, csv_rows = [], []
    for env in dict.fromkeys(e for e, _ in groups):
        pooled: list[float] = []
        for a, b in pairs:
            runs_a, runs_b = groups.get((env, a), []), groups.get((env, b), [])
            both = paired_finals(runs_a, runs_b, metric)
            if not both:
                continue
            diffs = [fa - fb for fa, fb in both.values()]
            pooled += diffs
            x = np.array([float(r.rows[-1][metric]) for r in runs_a])
            y = np.array([float(r.rows[-1][metric]) for r in runs_b])
            unpaired, fields = improvement(x, y)
            rows.append(_row(env, f"{a} against {b}", diffs, unpaired))
            row: dict[str, Any] = {"env": env, "a": a, "b": b, "seeds": list(both), "differences": diffs}
            row |= {"mean_difference": float(np.mean(diffs)), "sign_flip_p": sign_flip_p(np.array(diffs)), **fields}
            csv_rows.append(row)
        if len(pairs) > 1 and pooled:
            rows.append(_row(env, "every pair together", pooled, "—"))
            csv_rows.append(
                {"env": env, "a": "every pair", "b": "", "differences": pooled}
                | {"mean_difference": float(np.mean(pooled)), "sign_flip_p": sign_flip_p(np.array(pooled))}
            )
    if not rows:
        return "", []
    text = (
        "Each pair: the final of A minus the final of B for each seed both have at the same step; the paired "
        "permutation p of no difference (each seed's two runs swapped or not: 2^m assignments of m differences, so m "
        "differences of one sign give p = 2 / 2^m, 0.125 for 4 and 0.0078 for 8); beside it the unpaired "
        f"P(A > B) over every pair of runs and its permutation p (statistic: {PERMUTATION_STATISTIC}). Every pair "
        "together: each (pair, seed) difference counted as one exchangeable pair. Statistic of the paired test: "
        f"{SIGN_FLIP_STATISTIC}. Every p here is exploratory (uncorrected for the other tests of the page) "
        "unless its comparison is listed under Primary comparisons.\n\n"
    )
    return text + markdown_table(HEADER, rows), csv_rows
