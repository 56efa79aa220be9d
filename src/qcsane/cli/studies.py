"""``qcsane robustness | sensitivity | compare``: the paper's Fig. 5, Table II and Table III."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from qcsane.cli.common import add_untrained_flag, check_trained
from qcsane.studies.defaults import ROBUSTNESS as GRID


def add_grid_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("robustness grid")
    sigmas = " ".join(f"{s:g}" for s in GRID["sigmas"])
    g.add_argument("--sigmas", type=float, nargs="+", default=GRID["sigmas"], help=f"noise stds (default {sigmas})")
    g.add_argument("--seeds", type=int, default=GRID["seeds"], help=f"seeds per cell (default {GRID['seeds']})")
    g.add_argument(
        "--episodes", type=int, default=GRID["episodes"], help="episodes per seed and cell (default %(default)s)"
    )
    g.add_argument(
        "--dims",
        nargs="+",
        default=[GRID["dims"]],
        help=f"'all' or state dimensions, as 0 3 5 or 0,3,5 (default {GRID['dims']})",
    )
    g.add_argument(
        "--noise-space",
        choices=["raw", "normalized"],
        default=GRID["noise_space"],
        help="add the noise to the raw sensor reading or to the normalised network input (default %(default)s)",
    )
    g.add_argument("--agent", choices=["selected", "all"], default=GRID["agent"], help="which agents to evaluate")
    g.add_argument("--model", choices=["best", "last"], default=GRID["model"], help="which model of a run directory")
    g.add_argument("--workers", type=int, help="processes (default: one per core)")


def params_from_args(args: argparse.Namespace) -> dict[str, Any]:
    from qcsane.studies.paper.robustness import grid_params

    return grid_params(
        sigmas=args.sigmas,
        seeds=args.seeds,
        episodes=args.episodes,
        dims=",".join(args.dims),
        noise_space=args.noise_space,
        agent=args.agent,
        model=args.model,
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robustness", help="Fig. 5: Gaussian noise in one state dimension at a time")
    p.add_argument("target", help="run directory or model file")
    p.add_argument("--out", help="output folder (default: the run directory)")
    p.add_argument("--no-progress", action="store_true", help="no progress display")
    add_grid_flags(p)
    add_untrained_flag(p)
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
    from qcsane.studies.paper.robustness_run import run_robustness

    params = params_from_args(args)
    out = Path(args.out) if args.out else None
    check = lambda model, path: check_trained(model, path, args.allow_untrained)  # noqa: E731
    result = run_robustness(args.target, params, out, args.workers, not args.no_progress, check)
    meta = result["meta"]
    print(
        f"{meta['episodes']} episodes, {meta['steps']} steps in {meta['seconds']:.1f} s; "
        "wrote robustness.csv, robustness_summary.csv, robustness_heatmap.png, robustness_table.md and "
        f"robustness.json (settings and summary) to {result['out']}; its clean and noisy episodes use the grid's "
        "own reset seeds (--seeds x --episodes), not those of evaluate, attack and shift: its clean return differs"
    )
    return 0


def cmd_sensitivity(args: argparse.Namespace) -> int:
    from qcsane.studies.paper.sensitivity import sensitivity

    field = sensitivity(args.runs, Path(args.out), params_from_args(args), args.parameter, args.workers)
    print(f"sensitivity to {field}: wrote sensitivity.md/.tex/.csv and sensitivity_std_heatmap.png to {args.out}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from qcsane.studies.paper.compare import compare

    compare(args.runs, Path(args.out), params_from_args(args), args.labels, args.workers)
    print(f"wrote compare_heatmap.png and compare_table.md to {args.out}")
    return 0
