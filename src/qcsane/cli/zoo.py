"""``qcsane zoo add|list|verify``: the trained-agent folder (:mod:`qcsane.rundir.zoo`)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from qcsane.cli.common import CLIError

DEFAULT_ZOO = "zoo"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "zoo",
        help="trained agents kept with their settings and scores: add a run's model, list, verify digests",
        description="A zoo entry ZOO/<env>/<variant>/seed<N>/ holds a run's model in a slim form (actor, critics, "
        "normaliser, config and spaces; no optimiser state, target critics or buffer), its config.json, "
        "metrics.csv and evaluate.json, and a manifest of SHA-256 digests. evaluate, attack, shift, robustness, "
        "energy and export take an entry as they take a run directory, and refuse one whose digests differ.",
    )
    act = p.add_subparsers(dest="action", required=True, metavar="add|list|verify")
    a = act.add_parser("add", help="add the model of one or more run directories")
    a.add_argument("runs", nargs="+", help="run directories")
    a.add_argument("--zoo", default=DEFAULT_ZOO, help="the trained-agent folder (default %(default)s)")
    a.add_argument("--variant", help="the entry's variant name (default: the run directory's parent folder)")
    a.add_argument("--which", choices=["best", "last"], help="which model (default best)")
    a.add_argument(
        "--match",
        type=float,
        metavar="RETURN",
        help="instead, the snapshot whose held-out return is nearest RETURN, as the entry seed<N>-matched "
        "(for comparisons at matched quality once the run's models/ are gone)",
    )
    a.add_argument("--replace", action="store_true", help="replace an entry that holds another model")
    for name, what in (("list", "list the entries with their bytes and scores"), ("verify", "check every digest")):
        q = act.add_parser(name, help=what)
        q.add_argument("zoo", nargs="?", default=DEFAULT_ZOO, help="the trained-agent folder (default %(default)s)")
        q.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_zoo)


def cmd_zoo(args: argparse.Namespace) -> int:
    from qcsane.rundir import zoo

    if args.action == "add":
        if args.variant and len(args.runs) > 1:
            raise CLIError("--variant names one run's entry; give one run directory with it")
        if args.match is not None and args.which is not None:
            raise CLIError("--match picks the snapshot nearest a return, --which the best or last model: give one")
        for run in args.runs:
            added = zoo.add(run, args.zoo, args.variant, args.which or "best", args.replace, args.match)
            what = "already in the zoo" if added.same else "added"
            print(f"{what}: {added.path} ({added.model_bytes:,} bytes of model)")
        return 0
    if args.action == "verify":
        checked = zoo.verify(args.zoo)
        print(json.dumps({"verified": [str(p) for p in checked]}) if args.json else f"{len(checked)} entries verified")
        return 0
    rows: list[dict[str, Any]] = [{**zoo.describe(p), "path": str(p)} for p in zoo.entries(args.zoo)]
    if args.json:
        print(json.dumps(rows))
        return 0
    for r in rows:
        score = "" if r.get("evaluate_return") is None else f", held-out return {r['evaluate_return']:.1f}"
        if "matched" in r:
            m = r["matched"]
            score += f", matched to {m['target']:g} (held-out return {m['eval_return_heldout']:.1f})"
        print(f"{r['path']}: step {r['steps_trained']}, {r['bytes']:,} bytes, commit {str(r['git_commit'])[:7]}{score}")
    print(f"{len(rows)} entries, {sum(r['bytes'] for r in rows):,} bytes")
    return 0
