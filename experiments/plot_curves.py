"""Learning curves (test return of the selected agent, mean and range over seeds) for runs under a folder.

Usage: python experiments/plot_curves.py RUNS_FOLDER OUT.png
"""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from qcsane.files import read_csv  # noqa: E402


def main(root: str, out: str) -> None:
    curves: dict[str, list[tuple[np.ndarray, np.ndarray]]] = defaultdict(list)
    for metrics in sorted(Path(root).glob("*/metrics.csv")):
        rows = read_csv(metrics)
        if rows:
            variant = metrics.parent.name.rsplit("-seed", 1)[0]
            steps = np.array([float(r["step"]) for r in rows])
            curves[variant].append((steps, np.array([float(r["eval_return_selected"]) for r in rows])))
    fig, ax = plt.subplots(figsize=(6, 3.6), constrained_layout=True)
    for variant, runs in curves.items():
        n = min(len(s) for s, _ in runs)
        steps = runs[0][0][:n]
        values = np.stack([v[:n] for _, v in runs])
        ax.plot(steps, values.mean(0), label=f"{variant} ({len(runs)} seeds)")
        ax.fill_between(steps, values.min(0), values.max(0), alpha=0.2)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("test return (selected agent)")
    ax.set_title(Path(root).name)
    ax.legend()
    fig.savefig(out, dpi=130)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
