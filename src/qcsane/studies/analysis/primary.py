"""The comparisons a write-up fixes before its runs (``qcsane report --primary``), each with its test, and Holm's
correction across them; every other p of a report is exploratory.

A comparison is ``A:B`` (variant A against B on the report's metric: the final of each seed's run) or
``A:B:kept`` (the share of its own clean return each seed's model keeps under the strongest attack at the
environment's standard eps, from the runs' ``attack.json``). Each gets P(A > B) over every pair of runs, its
bootstrap interval, the exact two-sided permutation p (statistic: :data:`PERMUTATION_STATISTIC`) and the
Holm-adjusted p over the family; a comparison with no runs on one side is listed and left out of the family.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from qcsane.errors import StudyError
from qcsane.studies.analysis.aggregate import PERMUTATION_STATISTIC, Run, grouped, holm, improvement, p_text
from qcsane.studies.figures.tables import markdown_table

QUANTITIES = ("final", "kept")
ALPHA = 0.05
"""The family-wise error rate the verdicts are stated at."""


@dataclass(frozen=True)
class Comparison:
    a: str
    b: str
    quantity: str = "final"

    @property
    def name(self) -> str:
        return f"{self.a}:{self.b}" + ("" if self.quantity == "final" else f":{self.quantity}")


def parse_primary(text: str) -> Comparison:
    """``"A:B"`` or ``"A:B:kept"``; anything else is refused, saying what a comparison looks like."""
    parts = text.split(":")
    if len(parts) == 2:
        parts.append("final")
    if len(parts) != 3 or not all(parts) or parts[0] == parts[1] or parts[2] not in QUANTITIES:
        raise StudyError(
            f"a primary comparison is A:B (final return) or A:B:kept (return kept under the strongest attack), "
            f"got {text!r}"
        )
    return Comparison(*parts)


def _values(members: list[Run], metric: str, quantity: str) -> np.ndarray:
    """Per seed's run: its final ``metric``, or the share of its clean return kept at the standard eps."""
    from qcsane.studies.analysis.attack_report import clean_return, strongest_by_eps
    from qcsane.studies.attacks.protocol import finished, standard_eps

    if quantity == "final":
        return np.array([float(m.rows[-1][metric]) for m in members])
    out = []
    for m in members:
        path = m.path / "attack.json"
        result = json.loads(path.read_text()) if path.exists() else None
        if result is None or not finished(result):
            continue  # no whole grid: this seed is not in the comparison (the table says how many are)
        eps = standard_eps(m.env)
        strongest = strongest_by_eps(result["cells"])
        clean = clean_return(result)
        near = [e for e in strongest if math.isclose(e, eps, rel_tol=1e-6)]
        if near and clean > 0:
            out.append(strongest[near[0]]["return"] / clean)
    return np.array(out)


def primary_section(runs: list[Run], metric: str, comparisons: list[Comparison]) -> tuple[str, list[dict[str, Any]]]:
    """Markdown and CSV rows of the primary comparisons, per environment, with Holm's correction within each."""
    groups = grouped(runs)
    variants = sorted({g for _, g in groups})
    for c in comparisons:
        for v in (c.a, c.b):
            if v not in variants:
                raise StudyError(f"primary {c.name}: {v!r} is not a variant of this sweep ({', '.join(variants)})")
    rows: list[list[Any]] = []
    csv_rows: list[dict[str, Any]] = []
    for env in dict.fromkeys(e for e, _ in groups):
        found = []
        for c in comparisons:
            x = _values(groups.get((env, c.a), []), metric, c.quantity)
            y = _values(groups.get((env, c.b), []), metric, c.quantity)
            found.append((c, x, y))
        tested = [(c, x, y) for c, x, y in found if len(x) and len(y)]
        adjusted = holm([improvement(x, y)[1]["poi_p"] for _, x, y in tested])
        for (c, x, y), p_holm in zip(tested, adjusted):
            text, fields = improvement(x, y)
            verdict = f"differ (Holm p < {ALPHA:g})" if p_holm < ALPHA else "no difference shown"
            what = f"final {metric}" if c.quantity == "final" else "kept under the strongest attack, standard eps"
            rows.append([env, c.name, what, f"{len(x)} x {len(y)}", text, p_text(p_holm), verdict])
            csv_rows.append(
                {"env": env, "comparison": c.name, "n_a": len(x), "n_b": len(y), **fields, "p_holm": p_holm}
            )
        for c, x, y in found:
            if not (len(x) and len(y)):
                rows.append([env, c.name, c.quantity, f"{len(x)} x {len(y)}", "no runs on one side", "—", "not tested"])
    if not rows:
        return "", []
    text = (
        "The comparisons fixed before the runs (`qcsane report --primary`), and only these, are corrected for "
        f"multiplicity: Holm's step-down adjustment across the {len(comparisons)} of them per environment, at a "
        f"family-wise {ALPHA:g}. Each: P(A > B) over every pair of a run of A and one of B [95% bootstrap "
        f"interval], the exact two-sided permutation p (statistic: {PERMUTATION_STATISTIC}) and its Holm-adjusted "
        "p. Every other p of this report is exploratory.\n\n"
    )
    header = ["env", "comparison", "quantity", "runs (A x B)", "P(A > B) [95% CI], permutation p", "Holm p", "at 0.05"]
    return text + markdown_table(header, rows), csv_rows
