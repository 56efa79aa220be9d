"""``qcsane report SWEEP_DIR`` and ``qcsane plot curves | agents``: aggregate a sweep, draw its figures."""

from __future__ import annotations

import argparse
from pathlib import Path

from qcsane.cli.common import CLIError, command_line, record_command


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="a Markdown report of a sweep: returns, curves, robustness, sensitivity")
    p.add_argument("sweep", help="sweep directory (the spec's out), or any folder of run directories")
    p.add_argument("--out", help="folder for report.md and its figures (default: the sweep directory)")
    p.add_argument(
        "--metric",
        default="heldout",
        help="what variants are compared on: heldout (default: the selected agent on unseen reset seeds), "
        "published (the paper's: the best agent on its selection episodes) or a metrics.csv column",
    )
    p.add_argument("--baseline", help="variant to compare every other with (probability of improvement)")
    p.add_argument("--target", type=float, help="also list the first step each seed reached this return")
    p.add_argument(
        "--pair",
        action="append",
        metavar="A:B",
        help="also compare variant A with B seed by seed (repeatable; e.g. qc-sane:qc-sane-mse for the critic loss)",
    )
    p.add_argument(
        "--primary",
        action="append",
        metavar="A:B[:kept]",
        help="a comparison fixed before the runs (repeatable): A against B on the final return, or with :kept on the "
        "share of clean return kept under the strongest attack at the standard eps; Holm-corrected across them, "
        "every other p of the report exploratory",
    )
    p.add_argument(
        "--step",
        type=int,
        help="report the runs as of this step (e.g. 50000 of a 100,000-step study): each run's test round there is "
        "its final; runs without one are left out and named, and so are the studies of the final models",
    )
    p.set_defaults(func=cmd_report)

    plot = sub.add_parser("plot", help="figures: learning curves of a sweep, or a run's states by acting agent")
    kinds = plot.add_subparsers(dest="kind", required=True, metavar="KIND")
    c = kinds.add_parser("curves", help="one panel per environment, one line per variant (mean and 95%% band)")
    c.add_argument("sweep", help="sweep directory")
    c.add_argument(
        "--metric",
        default="heldout",
        help="heldout (default), published or any metrics.csv column (e.g. critic_bias, dq_da_norm, logp)",
    )
    c.add_argument("--out", required=True, help="PNG to write; its data is written beside it (fig.png: fig.csv)")
    c.set_defaults(func=cmd_curves)
    e = kinds.add_parser(
        "pareto",
        help="return kept against the energy ratio to the same-size MLP with weight reads, one point per measured "
        "model (energy.json), and the Pareto front",
    )
    e.add_argument(
        "folders",
        nargs="+",
        help="sweep folders whose runs (or their snapshots' subfolders) hold energy.json; the variants' runs at the "
        "preset's settings are the baseline of the return kept",
    )
    e.add_argument("--metric", default="heldout", help="the return: heldout (default), published or a column")
    e.add_argument("--step", type=int, help="only the models measured at this step (energy.json's steps_trained)")
    e.add_argument("--goal-ratio", type=float, default=2.0, help="the goal's energy ratio with reads (default 2)")
    e.add_argument("--goal-kept", type=float, default=0.95, help="the goal's share of return kept (default 0.95)")
    e.add_argument("--out", required=True, help="PNG to write; its points are written beside it (fig.png: fig.csv)")
    e.set_defaults(func=cmd_pareto)
    a = kinds.add_parser("agents", help="t-SNE (or PCA) of a run's visited states, coloured by the acting agent")
    a.add_argument("run", help="run directory")
    a.add_argument("--method", choices=["tsne", "pca"], default="tsne", help="embedding (default tsne)")
    a.add_argument("--points", type=int, default=3000, help="states drawn at random from the buffer (default 3000)")
    a.add_argument("--out", help="PNG to write (default RUN/agents_<method>.png)")
    a.set_defaults(func=cmd_agents)


def cmd_report(args: argparse.Namespace) -> int:
    from qcsane.studies.analysis.aggregate import metric_column
    from qcsane.studies.analysis.pairs import parse_pair
    from qcsane.studies.analysis.primary import parse_primary
    from qcsane.studies.analysis.report import build_report

    pairs = [parse_pair(p) for p in args.pair or []]
    primary = [parse_primary(p) for p in args.primary or []]
    if args.step is not None and args.step < 1:
        raise CLIError(f"--step must be a positive step, got {args.step}")
    path = build_report(
        args.sweep,
        args.out,
        command_line(args),
        metric_column(args.metric),
        args.baseline,
        args.target,
        pairs,
        primary,
        args.step,
    )
    record_command(args.sweep, args)
    figures = sorted(p.name for p in path.parent.glob("*.png") if p.name != "curves.png")
    extra = f" and {', '.join(figures)}" if figures else ""
    print(f"wrote {path} (with returns.csv, curves.csv, curves.png{extra} beside it)")
    return 0


def cmd_curves(args: argparse.Namespace) -> int:
    from qcsane.files import write_csv
    from qcsane.studies.analysis.aggregate import curves, find_runs, metric_column, metric_label
    from qcsane.studies.figures.plots import curve_panels

    if not args.out.endswith(".png"):
        raise CLIError(f"--out must name a .png file, got {args.out}")
    metric = metric_column(args.metric)
    rows = curves(find_runs(args.sweep), metric)
    out = Path(args.out)
    caption = curve_panels(rows, out, metric_label(metric))
    write_csv(out.with_suffix(".csv"), rows)
    record_command(args.sweep, args)
    print(f"wrote {out} ({metric}: {caption}) and {out.with_suffix('.csv')}")
    return 0


def cmd_pareto(args: argparse.Namespace) -> int:
    from qcsane.files import write_csv
    from qcsane.studies.analysis.aggregate import metric_column
    from qcsane.studies.analysis.energy_front import find_points, front, kept
    from qcsane.studies.figures.plots import pareto_figure

    if not args.out.endswith(".png"):
        raise CLIError(f"--out must name a .png file, got {args.out}")
    if args.goal_ratio <= 0 or not 0 < args.goal_kept <= 1:
        raise CLIError("--goal-ratio must be positive and --goal-kept in (0, 1]")
    points, other = find_points(args.folders, metric_column(args.metric), args.step)
    shares = kept(points)
    on_front = front([p.ratio_reads for p in points], shares)
    rows = [
        {
            "group": p.group,
            "seed": p.seed,
            "step": p.step,
            "sops_per_mac": p.sops_per_mac,
            "ratio": p.ratio,
            "ratio_reads": p.ratio_reads,
            "return": p.ret,
            "kept": share,
            "front": on,
            "energy": str(p.path),
        }
        for p, share, on in zip(points, shares, on_front)
    ]
    out = Path(args.out)
    at = f" at step {args.step}" if args.step is not None else ""
    caption = pareto_figure(
        rows, out, f"{points[0].env}{at}: {args.metric} return kept against energy", args.goal_ratio, args.goal_kept
    )
    write_csv(out.with_suffix(".csv"), rows)
    skipped = f"; {other} measured at other steps left out" if other else ""
    print(f"wrote {out} ({caption}{skipped}) and {out.with_suffix('.csv')}")
    return 0


def cmd_agents(args: argparse.Namespace) -> int:
    from qcsane.studies.analysis.agents import plot_agents

    if args.points < 10:
        raise CLIError("--points must be at least 10")
    out = args.out or str(Path(args.run) / f"agents_{args.method}.png")
    result = plot_agents(args.run, out, args.method, args.points)
    counts = ", ".join(f"{k}: {v}" for k, v in result["counts"].items())
    print(f"wrote {result['path']} ({counts})")
    return 0
