#!/usr/bin/env python
"""The energy tables of the result pages, from the runs' energy.json files (``qcsane energy RUN --out RUN``): per run,
each population's firing rate, SOPs per action over the same-size MLP's MACs, the energy ratio MLP / spiking
counting arithmetic only (neuron updates included) and with one weight read per synaptic event and per MAC, and
the mean return of the episodes counted; then per variant the median of each over its seeds.

Usage: python experiments/energy_table.py ENV_DIR VARIANT [VARIANT ...]
  e.g. python experiments/energy_table.py docs/results/reacher/Reacher-v4 qc-sane popsan
"""

import json
import statistics
import sys
from pathlib import Path


def entry(report: dict) -> list[float]:
    totals = report["totals"]
    rates = [layer["firing_rate"] for layer in report["layers"]]
    returns = report["episodes"]["returns"]
    ratio_mem = totals["ratios_with_memory"]["mlp_with_neurons"]
    sops = totals["sops_per_action"] / totals["mlp_macs_per_action"]
    return [*rates, sops, totals["ratio"], ratio_mem, sum(returns) / len(returns)]


def main() -> None:
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    root, variants = Path(sys.argv[1]), sys.argv[2:]
    found = {v: sorted((root / v).glob("seed*/energy.json")) for v in variants}
    if not any(found.values()):
        sys.exit(f"no energy.json under {root} for {', '.join(variants)}")
    first = json.loads(next(f for files in found.values() for f in files).read_text())
    names = [layer["name"] for layer in first["layers"]]
    header = ["run", *(f"rate {n}" for n in names), "SOPs / MLP MAC", "MLP / spiking", "with reads", "return"]
    print("| " + " | ".join(header) + " |")
    print("|---" * len(header) + "|")
    medians = {}
    for variant, files in found.items():
        rows = [entry(json.loads(f.read_text())) for f in files]
        for f, row in zip(files, rows):
            print(f"| {variant} {f.parent.name} | " + " | ".join(_cell(x) for x in row) + " |")
        if rows:
            medians[variant] = ([statistics.median(col) for col in zip(*rows)], len(rows))
    for variant, (row, n) in medians.items():
        print(f"| **{variant}, median of {n}** | " + " | ".join(_cell(x) for x in row) + " |")


def _cell(x: float) -> str:
    return f"{x:,.3f}" if abs(x) < 10 else f"{x:,.1f}"


if __name__ == "__main__":
    main()
