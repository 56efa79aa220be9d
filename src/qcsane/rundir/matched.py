"""Comparisons at matched quality: the snapshot of a run whose held-out return is nearest a target return.

A robustness figure of a policy that falls at once says little beside one of a policy that
hops: "kept 98%" of little is little. Attacking each variant's snapshot (``models/``, kept by
``--snapshots``) whose held-out return is nearest a common target compares policies of
similar clean quality; the usual target is the weakest variant's best held-out return.
``qcsane attack RUN --match R`` and ``qcsane shift RUN --match R`` write into ``RUN/matched/``,
and ``qcsane report`` tables those beside the best models.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from qcsane.errors import StudyError
from qcsane.rundir import SNAPSHOTS, snapshot
from qcsane.rundir.layout import METRICS

MATCHED = "matched"
"""The folder under a run directory that its matched-quality results go to."""
COLUMN = "eval_return_heldout"
"""The metric a snapshot is matched on (the selected agent's held-out test return at that step)."""


def nearest_snapshot(run_dir: Path, target: float) -> tuple[Path, dict[str, Any]]:
    """The snapshot whose held-out return is nearest ``target`` (the earlier step on a tie), and what matched."""
    if not math.isfinite(target):
        raise StudyError(f"the matched return must be finite, got {target}")
    metrics = run_dir / METRICS
    if not metrics.exists():
        raise StudyError(f"matching a return needs a run directory with metrics.csv; {run_dir} has none")
    with metrics.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get(COLUMN) not in (None, "")]
    candidates = [(int(r["step"]), float(r[COLUMN])) for r in rows if snapshot(run_dir, int(r["step"])).exists()]
    if not candidates:
        raise StudyError(
            f"run {run_dir} has no snapshots ({SNAPSHOTS}/) with a held-out return; train it with snapshots kept"
        )
    step, value = min(candidates, key=lambda c: (abs(c[1] - target), c[0]))
    info = {"target": target, "step": step, COLUMN: value}
    return snapshot(run_dir, step), info
