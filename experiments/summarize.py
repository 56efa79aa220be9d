"""Table of final and best test returns (mean and spread over seeds) for runs under a folder."""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from qcsane.files import read_csv
from qcsane.studies.tables import markdown_table


def main(root: str, target: float | None = None) -> None:
    groups: dict[str, list[dict[str, float]]] = defaultdict(list)
    for metrics in sorted(Path(root).glob("*/metrics.csv")):
        rows = read_csv(metrics)
        if not rows:
            continue
        variant = metrics.parent.name.rsplit("-seed", 1)[0]
        returns = [float(r["eval_return_selected"]) for r in rows]
        first = [float(r["step"]) for r in rows if target is not None and float(r["eval_return_selected"]) >= target]
        groups[variant].append(
            {
                "final": returns[-1],
                "best": max(returns),
                "steps": float(rows[-1]["step"]),
                "time_min": float(rows[-1]["time_s"]) / 60,
                "first": first[0] if first else float("nan"),
            }
        )
    header = ["variant", "seeds", "steps", "final test return (mean ± std)", "best test return (mean ± std)"]
    header.append("minutes/run")
    if target is not None:
        header.append(f"first step with test return >= {target:g} (per seed)")
    table = []
    for variant, runs in groups.items():
        final = np.array([r["final"] for r in runs])
        best = np.array([r["best"] for r in runs])
        row = [variant, len(runs), int(runs[0]["steps"]), f"{final.mean():.1f} ± {final.std():.1f}"]
        row += [f"{best.mean():.1f} ± {best.std():.1f}", f"{np.mean([r['time_min'] for r in runs]):.1f}"]
        if target is not None:
            row.append(", ".join(f"{r['first']:.0f}" for r in runs))
        table.append(row)
    print(markdown_table(header, table), end="")


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]) if len(sys.argv) > 2 else None)
