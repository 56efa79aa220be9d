#!/usr/bin/env python
"""How a longer study's runs begin against a shorter study's runs of the same trials: every deterministic column of
``metrics.csv`` (all but the wall clock) at each of the shorter run's test rounds, by
``qcsane.studies.analysis.reproduce.compare_rows`` (bit for bit, or the first difference and the largest relative
difference per column), with the held-out returns at the shorter run's last round and the CPU kinds of both.

Usage: python experiments/prefix_compare.py LONG_ROOT SHORT_ROOT
  e.g. python experiments/prefix_compare.py docs/results/halfcheetah-100k docs/results/halfcheetah
  (a trial is the same relative path, env/variant/seed<N>, under both; runs of one root alone are listed apart)
"""

import json
import sys
from pathlib import Path

from qcsane.files import read_csv
from qcsane.studies.analysis.aggregate import cpu_kind
from qcsane.studies.analysis.reproduce import compare_rows, kind

HELDOUT = "eval_return_heldout"


def runs(root: Path) -> dict[str, Path]:
    return {str(m.parent.relative_to(root)): m.parent for m in sorted(root.rglob("metrics.csv"))}


def main() -> None:
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    long_root, short_root = Path(sys.argv[1]), Path(sys.argv[2])
    long, short = runs(long_root), runs(short_root)
    print(
        "| trial | rounds | columns | verdict | first difference | held-out, long (short) | CPU kinds, long / short |"
    )
    print("|---|---|---|---|---|---|---|")
    for name in sorted(set(long) & set(short)):
        recorded, now = read_csv(short[name] / "metrics.csv"), read_csv(long[name] / "metrics.csv")
        now = now[: len(recorded)]
        result = compare_rows(recorded, now)
        first = result["first_difference"]
        where = "—" if first is None else f"step {first['step']}, {first['column']}"
        last = min(len(recorded), len(now)) - 1
        returns = (
            f"{float(now[last][HELDOUT]):,.1f} ({float(recorded[last][HELDOUT]):,.1f}) at {recorded[last]['step']}"
        )
        kinds = " / ".join(cpu_kind(json.loads((d / "config.json").read_text())) for d in (long[name], short[name]))
        print(
            f"| {name} | {result['rows']} | {len(result['columns'])} | {kind(result)} | {where} | {returns} | {kinds} |"
        )
    for label, only in (("long", set(long) - set(short)), ("short", set(short) - set(long))):
        if only:
            print(f"\nonly in the {label} root: {', '.join(sorted(only))}")


if __name__ == "__main__":
    main()
