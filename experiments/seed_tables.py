#!/usr/bin/env python
"""The per-seed tables of docs/results/halfcheetah.md, from the run files: for one seed, the held-out test
return of each variant at each epoch with the published metric in brackets, then the best model's
deterministic evaluation (the selected agent, and the other agents beside it).

Usage: python experiments/seed_tables.py [--decimals=N] ENV_DIR SEED [VARIANT ...]
  e.g. python experiments/seed_tables.py docs/results/halfcheetah/HalfCheetah-v5 1 qc-sane qc-sane-mse popsan
Variants default to every folder of ENV_DIR that has the seed; a variant without that seed is left out.
Returns are printed to one decimal, or N (Reacher's returns are a few units: docs/results/reacher.md uses 2).
"""

import json
import sys
from pathlib import Path

from qcsane.files import read_csv

DECIMALS = 1


def cell(value: float) -> str:
    return f"{value:,.{DECIMALS}f}"


def evaluation(run: Path) -> str:
    """The best model's mean return over the evaluation episodes: the selected agent, then the others."""
    file = run / "evaluate.json"
    if not file.exists():
        return "—"
    result = json.loads(file.read_text())
    means, selected = result["mean"], result["selected"]
    if len(means) == 1:
        return cell(means[0])
    others = [i for i in range(len(means)) if i != selected]
    rest = ", ".join(cell(means[i]) for i in others)
    return f"{cell(means[selected])} (agent {selected}; agents {', '.join(map(str, others))}: {rest})"


def main() -> None:
    global DECIMALS
    argv = sys.argv[1:]
    if argv and argv[0].startswith("--decimals="):
        DECIMALS = int(argv.pop(0).split("=", 1)[1])
    if len(argv) < 2:
        sys.exit(__doc__)
    root, seed = Path(argv[0]), int(argv[1])
    variants = argv[2:] or sorted(p.name for p in root.iterdir() if p.is_dir())
    runs = {v: root / v / f"seed{seed}" for v in variants if (root / v / f"seed{seed}" / "metrics.csv").exists()}
    if not runs:
        sys.exit(f"no run of seed {seed} under {root}")
    rows = {v: read_csv(run / "metrics.csv") for v, run in runs.items()}
    steps = sorted({int(float(r["step"])) for table in rows.values() for r in table})
    print("| step | " + " | ".join(runs) + " |")
    print("|---" * (len(runs) + 1) + "|")
    for step in steps:
        cells = []
        for table in rows.values():
            row = next((r for r in table if int(float(r["step"])) == step), None)
            if row is None:
                cells.append("—")
                continue
            cells.append(f"{cell(float(row['eval_return_heldout']))} ({cell(float(row['eval_return_selected']))})")
        print(f"| {step:,} | " + " | ".join(cells) + " |")
    print("| best model, evaluation episodes | " + " | ".join(evaluation(run) for run in runs.values()) + " |")


if __name__ == "__main__":
    main()
