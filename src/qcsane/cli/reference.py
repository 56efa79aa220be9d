"""``python -m qcsane.reference``: train the plain reference QC_SANE (the published structure) on its own."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from qcsane.cli.common import add_config_flags, config_from_args
from qcsane.config import PRESETS
from qcsane.errors import QcsaneError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        allow_abbrev=False,
        prog="python -m qcsane.reference",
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
    return p


def main(argv: list[str] | None = None) -> int:
    from qcsane.reference.loop import train

    args = build_parser().parse_args(argv)
    try:
        if args.total_steps is not None and args.total_steps < 1:
            raise QcsaneError("--total-steps must be at least 1")
        if args.threads is not None:
            torch.set_num_threads(args.threads)
        config, _ = config_from_args(args)
        dtype = torch.float64 if args.float64 else torch.float32
        rows = train(args.env, config, args.total_steps, Path(args.out), dtype, progress=True)
    except QcsaneError as exc:
        print(f"python -m qcsane.reference: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("python -m qcsane.reference: interrupted", file=sys.stderr)
        return 130
    last, where = rows[-1], Path(args.out) / "metrics.csv"
    print(f"done: step {last['step']}, test return {last['eval_return_selected']:.2f}; wrote {where}")
    return 0
