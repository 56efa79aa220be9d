"""``qcsane bench``: update speed of every backend against the reference, FLOPs, peak, acting latency."""

from __future__ import annotations

import argparse
import json

from qcsane.cli.common import CLIError
from qcsane.runtime import BACKENDS, DEVICES, PRECISIONS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="time the update (each backend and the reference), FLOPs, matmul peak and acting latency",
        description="Times, in one process and interleaved, one update of the default configuration at "
        "Walker2d sizes on each backend and precision asked for and on the reference (published "
        "structure); prints medians.",
    )
    p.add_argument("--n-agents", type=int, default=3, help="agents n (default 3)")
    p.add_argument(
        "--n-quantiles", type=int, default=3, help="number c of quantile heads (default 3; train's --quantiles: levels)"
    )
    p.add_argument("--obs-dim", type=int, default=17, help="observation size (default 17, Walker2d)")
    p.add_argument("--act-dim", type=int, default=6, help="action size (default 6, Walker2d)")
    p.add_argument("--batch", type=int, default=256, help="batch size (default 256)")
    p.add_argument("--device", default="cpu", choices=DEVICES, help="default cpu")
    p.add_argument("--repeats", type=int, default=5, help="timed blocks per variant (default 5)")
    p.add_argument("--inner", type=int, default=10, help="updates per timed block (default 10)")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    p.add_argument("--backends", nargs="+", choices=BACKENDS, default=list(BACKENDS), help="backends to time (all)")
    p.add_argument("--precision", nargs="+", choices=PRECISIONS, default=["fp32"], help="precisions to time (fp32)")
    p.add_argument("--skip-reference", action="store_true", help="do not time the reference")
    p.add_argument(
        "--first-update",
        action="store_true",
        help="also time each variant's first update in new processes, with an empty compile cache and then a warm one",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_bench)


def cmd_bench(args: argparse.Namespace) -> int:
    from qcsane.bench import format_table, run_bench

    for name in ("n_agents", "n_quantiles", "obs_dim", "act_dim", "batch", "repeats", "inner"):
        if getattr(args, name) < 1:
            raise CLIError(f"--{name.replace('_', '-')} must be at least 1")
    if args.threads is not None and args.threads < 1:
        raise CLIError("--threads must be at least 1")
    result = run_bench(
        args.n_agents,
        args.n_quantiles,
        args.obs_dim,
        args.act_dim,
        args.batch,
        args.device,
        args.repeats,
        args.inner,
        tuple(dict.fromkeys(args.backends)),
        tuple(dict.fromkeys(args.precision)),
        not args.skip_reference,
        args.threads,
        args.first_update,
    )
    print(json.dumps(result) if args.json else format_table(result))
    return 0
