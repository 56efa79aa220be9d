"""Retrain a run's first epoch with whatever qcsane is importable, and compare it with the run's metrics.csv.

Usage: PYTHONPATH=CHECKOUT/src python experiments/retrain_first_epoch.py RUN

``qcsane reproduce`` answers "does today's code train this run alike?". When it says "differs", this
script asks the same of another commit's code, e.g. the commit the run trained on (a worktree of it
on PYTHONPATH): if that commit matches bit for bit on this machine, the difference is a code change
since, not the CPU. It uses only the API every commit since the HalfCheetah study's has (``QCSANE``,
``Config.from_dict``, ``Runtime``, ``learn(callback=...)``), so it runs on the old code as is, and it
compares exactly, column by column (time_s and fps excluded: they are timings).
"""

from __future__ import annotations

import csv
import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

TIMINGS = ("time_s", "fps")


def first_epoch(run: Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The first epoch's metrics row of ``run``'s recorded config (``overrides`` replace config fields)."""
    try:
        from qcsane.algorithm import QCSANE
    except ImportError:  # commits before the algorithm had its own module (e.g. the Hopper ablation's 1dc2ec9)
        from qcsane.api import QCSANE  # type: ignore[no-redef]
    from qcsane.config import Config
    from qcsane.runtime import Runtime

    info = json.loads((run / "config.json").read_text())
    rows: list[dict[str, Any]] = []

    def keep_first(row: dict[str, Any]) -> bool:
        rows.append(dict(row))
        return False  # stop after the first epoch

    with tempfile.TemporaryDirectory(prefix="qcsane-first-epoch-") as tmp:
        config = Config.from_dict({**info["config"], **(overrides or {})})
        agent = QCSANE(info["env"]["env_id"], config, Runtime(**info.get("runtime", {})))
        agent.learn(callback=keep_first, run_dir=Path(tmp) / "run", tensorboard=False)
    return rows[0]


def main(run: Path) -> int:
    if not (run / "config.json").exists() or not (run / "metrics.csv").exists():
        print(f"{run} is not a run directory (config.json and metrics.csv)", file=sys.stderr)
        return 2
    with (run / "metrics.csv").open(newline="") as f:
        recorded = next(csv.DictReader(f), None)
    if recorded is None:
        print(f"{run}'s metrics.csv has no epoch to compare", file=sys.stderr)
        return 2
    now = first_epoch(run)
    differ = []
    for column, text in recorded.items():
        if column in TIMINGS or text == "" or column not in now:
            continue
        old, new = float(text), float(now[column])
        if not (old == new or (math.isnan(old) and math.isnan(new))):
            differ.append(f"{column}: {old!r} recorded, {new!r} now")
    compared = [c for c in recorded if c not in TIMINGS and recorded[c] != "" and c in now]
    print(f"{run}: {len(compared)} columns compared; " + ("bit for bit" if not differ else "differs"))
    for line in differ:
        print("  " + line)
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    sys.exit(main(Path(sys.argv[1])))
