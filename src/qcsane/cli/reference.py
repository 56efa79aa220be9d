"""``qcsane reference``: train the plain reference QC_SANE (the published structure) on its own."""

from __future__ import annotations

import argparse
from pathlib import Path

from qcsane.cli.common import CLIError, add_config_flags, config_from_args
from qcsane.config import PRESETS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reference",
        help="train the plain reference QC_SANE (the specification the fast paths are tested against)",
        description="Train the reference QC_SANE: one module per agent, one spike time step at a time, one critic "
        "at a time, Algorithm 1 written plainly (slow: the specification the fast paths are tested against). "
        "Writes OUT/metrics.csv with the columns of qcsane train's test returns and losses.",
    )
    p.add_argument("--env", required=True, help="Gymnasium id with Box spaces, e.g. InvertedPendulum-v5")
    p.add_argument("--variant", choices=list(PRESETS), help="named preset (default qc-sane)")
    p.add_argument("--config", help="YAML or JSON file of Config fields")
    p.add_argument("--total-steps", type=int, help="environment steps (sets epochs; the run stops there)")
    p.add_argument("--out", default="runs/reference", help="folder for metrics.csv (default runs/reference)")
    p.add_argument("--float64", action="store_true", help="compute in float64 (as the equality tests do)")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    for name in ("device", "backend", "precision", "acting"):  # config_from_args reads the runtime flags
        p.set_defaults(**{name: None})
    add_config_flags(p)
    p.set_defaults(func=cmd_reference)


def cmd_reference(args: argparse.Namespace) -> int:
    import torch

    from qcsane.reference.loop import train

    if args.total_steps is not None and args.total_steps < 1:
        raise CLIError("--total-steps must be at least 1")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    config, _ = config_from_args(args)
    dtype = torch.float64 if args.float64 else torch.float32
    rows = train(args.env, config, args.total_steps, Path(args.out), dtype, progress=True)
    last, where = rows[-1], Path(args.out) / "metrics.csv"
    print(f"done: step {last['step']}, test return {last['eval_return_selected']:.2f}; wrote {where}")
    return 0
