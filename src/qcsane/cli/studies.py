"""``qcsane robustness | sensitivity | compare``: the paper's Fig. 5, Table II and Table III."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from qcsane.studies.robustness import DEFAULT_SIGMAS, grid_params


def add_grid_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("robustness grid")
    g.add_argument(
        "--sigmas", type=float, nargs="+", default=list(DEFAULT_SIGMAS), help="noise stds (default 1 .. 0.2)"
    )
    g.add_argument("--seeds", type=int, default=10, help="seeds per cell (default 10)")
    g.add_argument("--episodes", type=int, default=5, help="episodes per seed and cell (default 5)")
    g.add_argument("--dims", default="all", help="'all' or a comma list such as 0,3,5")
    g.add_argument("--noise-space", choices=["raw", "normalized"], default="raw", help="before or after the normaliser")
    g.add_argument("--agent", choices=["selected", "all"], default="selected", help="which agents to evaluate")
    g.add_argument("--model", choices=["best", "last"], default="best", help="which model of a run directory")
    g.add_argument("--workers", type=int, help="processes (default: one per core)")


def params_from_args(args: argparse.Namespace) -> dict[str, Any]:
    return grid_params(args.sigmas, args.seeds, args.episodes, args.dims, args.noise_space, args.agent, args.model)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robustness", help="Fig. 5: Gaussian noise in one state dimension at a time")
    p.add_argument("target", help="run directory or model file")
    p.add_argument("--out", help="output folder (default: the run directory)")
    p.add_argument("--no-progress", action="store_true", help="no progress display")
    add_grid_flags(p)
    p.set_defaults(func=cmd_robustness)
    p = sub.add_parser("sensitivity", help="Tables II/III: runs that differ in quantiles or n_agents")
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--parameter", choices=["quantiles", "n_agents"], help="the varied field (default: detected)")
    add_grid_flags(p)
    p.set_defaults(func=cmd_sensitivity)
    p = sub.add_parser("compare", help="Fig. 5 panels of several variants on one colour scale")
    p.add_argument("runs", nargs="+", help="run directories")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--labels", nargs="+", help="panel titles (default: run folder names)")
    add_grid_flags(p)
    p.set_defaults(func=cmd_compare)


def cmd_robustness(args: argparse.Namespace) -> int:
    from qcsane.studies.robustness import run_robustness

    out = Path(args.out) if args.out else None
    result = run_robustness(args.target, params_from_args(args), out, args.workers, not args.no_progress)
    meta = result["meta"]
    print(
        f"{meta['episodes']} episodes, {meta['steps']} steps in {meta['seconds']:.1f} s; "
        "wrote robustness.csv, robustness_summary.csv, robustness_heatmap.png, robustness_table.md and "
        f"robustness.json (settings and summary) to {result['out']}"
    )
    return 0


def cmd_sensitivity(args: argparse.Namespace) -> int:
    from qcsane.studies.sensitivity import sensitivity

    field = sensitivity(args.runs, Path(args.out), params_from_args(args), args.parameter, args.workers)
    print(f"sensitivity to {field}: wrote sensitivity.md/.tex/.csv and sensitivity_std_heatmap.png to {args.out}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from qcsane.studies.sensitivity import compare

    compare(args.runs, Path(args.out), params_from_args(args), args.labels, args.workers)
    print(f"wrote compare_heatmap.png and compare_table.md to {args.out}")
    return 0
