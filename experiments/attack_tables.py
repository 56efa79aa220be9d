#!/usr/bin/env python
"""The attack tables of docs/results/attacks.md, from the runs' attack.json files.

Usage:
  python experiments/attack_tables.py cells ENV_DIR SEED [matched] VARIANT ...
      one seed's grid: every cell's mean ± std over its episodes and the share of the clean return it
      keeps, one pair of columns per variant, the strongest attack in bold; then each robust Sarsa
      fit's convergence check. With ``matched``, the grids of RUN/matched/ (and the snapshot's step).
  python experiments/attack_tables.py strongest ENV_DIR [matched] VARIANT ...
      per variant and seed: the strongest attack's mean return, the share kept and the method; then
      the median over the seeds (SA-DDPG's median model), as the report takes it: with an odd count
      one seed's model, named; with an even count the mean of the two middle ones, both named.
ENV_DIR is e.g. docs/results/halfcheetah/HalfCheetah-v5; a variant or seed without an attack.json, or whose grid is
unfinished (interrupted: no result yet), is left out (the unfinished ones named on stderr).
"""

import json
import statistics
import sys
from pathlib import Path
from typing import Any

from qcsane.studies.analysis.attack_report import strongest_by_eps
from qcsane.studies.attacks.protocol import finished

ORDER = ("clean", "random", "mad", "rs", "spsa", "critic", "sarsa")
"""The rows' order: no attack, then the policy's own objective (mad, then its gradient-free twins), then Q's."""


def load(run: Path, matched: bool) -> dict[str, Any] | None:
    file = run / "matched" / "attack.json" if matched else run / "attack.json"
    if not file.exists():
        return None
    result = json.loads(file.read_text())
    if not finished(result):  # an interrupted grid's strongest attack is that of the cells it reached
        print(f"left out: {file} is an unfinished grid ({len(result.get('cells', []))} cells)", file=sys.stderr)
        return None
    return result


def cells_of(result: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The cells by method (one eps per table: the largest the grid has, the standard eps of these runs)."""
    attacked = [c["eps"] for c in result["cells"] if c["method"] != "clean"]
    eps = max(attacked) if attacked else 0.0
    return {c["method"]: c for c in result["cells"] if c["method"] == "clean" or c["eps"] == eps}


def strongest(cells: dict[str, dict[str, Any]]) -> tuple[str, float, float]:
    """The report's strongest attack at the table's eps: (method, return, kept)."""
    attacked = [c for m, c in cells.items() if m != "clean"]
    worst = strongest_by_eps(attacked)[attacked[0]["eps"]]
    return worst["method"], worst["return"], worst["return"] / cells["clean"]["mean_return"]


def rank(method: str) -> tuple[int, str]:
    return ORDER.index(method.split(":")[0]), method


def cell_table(root: Path, seed: int, matched: bool, variants: list[str]) -> None:
    found = {v: load(root / v / f"seed{seed}", matched) for v in variants}
    grids = {v: g for v, g in found.items() if g is not None}
    if not grids:
        sys.exit(f"no attack.json of seed {seed} under {root}")
    cells = {v: cells_of(g) for v, g in grids.items()}
    methods = sorted({m for c in cells.values() for m in c}, key=rank)
    heads = " | ".join(f"{v}: mean ± episode std (ddof 0) | kept" for v in grids)
    print(f"| attack (evaluations per action) | {heads} |")
    print("|---" * (1 + 2 * len(grids)) + "|")
    if matched:
        snap = [
            f"step {g['matched']['step']:,}, held-out {g['matched']['eval_return_heldout']:,.1f} | "
            for g in grids.values()
        ]
        print("| snapshot (held-out return at training) | " + " | ".join(snap) + " |")
    for method in methods:
        row = []
        for c in cells.values():
            if method not in c:
                row.append("— | —")
                continue
            cell, clean = c[method], c["clean"]["mean_return"]
            text = f"{cell['mean_return']:,.1f} ± {cell['std_return']:,.1f}"
            if method == strongest(c)[0]:
                text = f"**{text}**"
            row.append(f"{text} | {100 * cell['mean_return'] / clean:.0f}%")
        passes = next((c[method]["passes_per_action"] for c in cells.values() if method in c), 0)
        print(f"| {method} ({passes}) | " + " | ".join(row) + " |")
    print()
    print("| robust Sarsa fit | " + " | ".join(grids) + " |")
    print("|---" * (1 + len(grids)) + "|")
    for method in (m for m in methods if m.startswith("sarsa")):
        row = []
        for c in cells.values():
            fit = c.get(method, {}).get("sarsa")
            row.append(
                "—"
                if fit is None
                else f"{'converged' if fit['converged'] else 'not converged'}: TD drift {100 * fit['td_drift']:.1f}%, "
                f"value error {100 * fit['value_error']:.1f}%"
            )
        print(f"| {method} | " + " | ".join(row) + " |")


def strongest_table(root: Path, matched: bool, variants: list[str]) -> None:
    seeds = sorted({int(p.name[4:]) for v in variants for p in (root / v).glob("seed*") if p.name[4:].isdigit()})
    if not any(load(root / v / f"seed{s}", matched) for v in variants for s in seeds):
        sys.exit(f"no attack.json of {', '.join(variants)} under {root}")
    print("| variant | " + " | ".join(f"seed {s}" for s in seeds) + " | median over seeds (the median model) |")
    print("|---" * (len(seeds) + 2) + "|")
    for v in variants:
        found: dict[int, tuple[str, float, float]] = {}
        for s in seeds:
            grid = load(root / v / f"seed{s}", matched)
            if grid is not None and "clean" in (c := cells_of(grid)) and len(c) > 1:
                found[s] = strongest(c)
        row = [f"{found[s][1]:,.1f} ({100 * found[s][2]:.0f}%, {found[s][0]})" if s in found else "—" for s in seeds]
        returns = [r for _, r, _ in found.values()]
        order = sorted(found, key=lambda s: found[s][1])
        mid = order[(len(order) - 1) // 2 : len(order) // 2 + 1]  # one seed, or the two middle ones
        named = " and ".join(f"seed {s}" for s in mid)
        middle = f"{statistics.median(returns):,.1f} ({named}, of {len(found)})" if returns else "—"
        print(f"| {v} | " + " | ".join(row) + f" | {middle} |")


def main() -> None:
    args = sys.argv[1:]
    matched = "matched" in args
    args = [a for a in args if a != "matched"]
    if len(args) >= 4 and args[0] == "cells" and args[2].isdigit():
        cell_table(Path(args[1]), int(args[2]), matched, args[3:])
    elif len(args) >= 3 and args[0] == "strongest":
        strongest_table(Path(args[1]), matched, args[2:])
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main()
