"""``qcsane train``: a new run, or the continuation of one; ``qcsane reproduce``: whether the code still trains one."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from qcsane.cli.common import (
    CLIError,
    add_config_flags,
    add_runtime_flags,
    config_flags_given,
    config_from_args,
    runtime_from_args,
)
from qcsane.config import PRESETS, Config
from qcsane.rundir.layout import CONFIG
from qcsane.runtime import Runtime
from qcsane.signals import exit_status

DEFAULT_OUT = "runs/qcsane"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train QC_SANE or one of the paper's ablations on a Gymnasium environment",
        description="Train QC_SANE (or an ablation preset) on a Gymnasium environment with Box spaces. "
        "Settings: the variant's preset, then --config FILE, then flags. The run directory gets "
        "config.json, metrics.csv, tensorboard/, model_best.pt, model_last.pt and a checkpoint; "
        "Ctrl-C saves a checkpoint and --resume continues exactly where the run stopped.",
    )
    p.add_argument("--env", help="Gymnasium id with Box spaces, e.g. Walker2d-v5")
    p.add_argument("--variant", choices=list(PRESETS), help="named preset (default qc-sane)")
    p.add_argument("--config", help="YAML or JSON file of Config fields (a base; flags override it)")
    p.add_argument("--out", help=f"run directory (default {DEFAULT_OUT})")
    p.add_argument(
        "--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint, with its settings"
    )
    p.add_argument("--overwrite", action="store_true", help="delete an existing run directory first")
    p.add_argument(
        "--total-steps",
        type=int,
        help="the run's length in environment steps from its step 0 (sets epochs; it stops there; tests at epoch ends)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress display")
    p.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard events")
    p.add_argument("--snapshots", action="store_true", help="keep every epoch's model in RUN/models/")
    add_runtime_flags(p)
    add_config_flags(p)
    p.set_defaults(func=cmd_train)

    r = sub.add_parser(
        "reproduce",
        help="retrain a run's first epochs with the current code and compare them with its metrics.csv",
        description="Retrain a run's first epochs from its recorded config, environment and runtime, in a "
        "temporary directory, and compare every deterministic metrics.csv column with the recorded rows: bit "
        "for bit, or the first difference and the largest relative differences. Writes RUN/reproduce.json, "
        "which qcsane report lists beside the runs' commits.",
    )
    r.add_argument("runs", nargs="+", help="run directories")
    r.add_argument("--epochs", type=int, default=1, help="epochs to retrain and compare (default 1)")
    r.add_argument(
        "--keep",
        metavar="DIR",
        help="train into this new directory and keep it (one run): the models of a run whose small files "
        "alone were kept, and the verdict says whether they are its own; a DIR holding an earlier retrain of "
        "this run (interrupted, or fewer epochs) is continued from its checkpoint",
    )
    r.add_argument("--snapshots", action="store_true", help="with --keep: every epoch's model in DIR/models/")
    r.set_defaults(func=cmd_reproduce)


def _resume_settings(args: argparse.Namespace) -> tuple[Config, Runtime, str, Path]:
    """The recorded config and runtime of the run in --resume (runtime flags may change the latter)."""
    ignored = config_flags_given(args) + [
        flag for flag, given in (("--env", args.env), ("--variant", args.variant), ("--config", args.config)) if given
    ]
    if ignored:
        raise CLIError(
            f"--resume continues the run with its recorded settings; remove {', '.join(ignored)} "
            "(only --total-steps, the runtime flags --device, --backend, --precision, --threads and display flags)"
        )
    run = Path(args.resume)
    if args.out and Path(args.out) != run:
        raise CLIError(f"--resume {run} continues in {run}; --out {args.out} names another directory")
    if args.overwrite:
        raise CLIError("--resume and --overwrite exclude each other")
    info_file = run / CONFIG
    if not run.is_dir():
        raise CLIError(f"cannot resume: there is no run directory {run}")
    if not info_file.exists():
        raise CLIError(f"cannot resume: {run} is not a run directory (no config.json)")
    info = json.loads(info_file.read_text())
    recorded = Runtime(**info.get("runtime", {}))
    return Config.from_dict(info["config"]), runtime_from_args(args, recorded), info["env"]["env_id"], run


def cmd_train(args: argparse.Namespace) -> int:
    from qcsane.algorithm import QCSANE

    if args.total_steps is not None and args.total_steps < 1:
        raise CLIError("--total-steps must be at least 1")
    if args.resume:
        config, runtime, env_id, out = _resume_settings(args)
    else:
        if not args.env:
            raise CLIError("--env is required (e.g. --env Walker2d-v5)")
        config, runtime = config_from_args(args)
        env_id, out = args.env, Path(args.out or DEFAULT_OUT)
    agent = QCSANE(env_id, config, runtime)
    total = args.total_steps if args.total_steps is not None else config.total_steps
    trainer = agent.run(  # --total-steps: the run's length from its step 0, whatever a resume restored
        total,
        out,
        progress=not args.no_progress,
        resume=bool(args.resume),
        overwrite=args.overwrite,
        tensorboard=not args.no_tensorboard,
        snapshots=args.snapshots,
    )
    if trainer.t < total:  # stopped by Ctrl-C or SIGTERM: its checkpoint is saved; the shell's status for it
        print(
            f"qcsane train: interrupted at step {trainer.t} of {total}; continue with --resume {out}", file=sys.stderr
        )
        return exit_status(trainer.stop_signal or signal.SIGINT)
    if trainer.rows and trainer.rows[-1]["step"] != trainer.t:  # test rounds come at epoch ends only
        print(
            f"stopped at step {trainer.t}, inside an epoch: the last test round was at step "
            f"{trainer.rows[-1]['step']}; --resume {out} --total-steps N continues it exactly"
        )
    elif trainer.rows:
        last = trainer.rows[-1]
        heldout = f"; held-out {last['eval_return_heldout']:.2f}" if "eval_return_heldout" in last else ""
        print(
            f"done: step {last['step']}, selected agent {last['selected_agent']}, test return "
            f"{last['eval_return_selected']:.2f} (the published metric: the selected agent on its selection "
            f"episodes; best {trainer.best_return:.2f}){heldout}; run directory {out}"
        )
    return 0


def recorded_portable(args: argparse.Namespace) -> bool:
    """Whether ``qcsane reproduce`` was given a run trained in portable mode: it is retrained so, in a process
    pinned before torch loads (read from config.json alone: nothing here may load torch)."""
    if getattr(args, "command", None) != "reproduce":
        return False
    for run in args.runs:
        try:
            if json.loads((Path(run) / "config.json").read_text()).get("runtime", {}).get("portable"):
                return True
        except (OSError, ValueError, AttributeError):
            continue  # reproduce itself says what is wrong with the run
    return False


def cmd_reproduce(args: argparse.Namespace) -> int:
    from qcsane.studies.analysis.reproduce import reproduce, verdict

    if args.epochs < 1:
        raise CLIError("--epochs must be at least 1")
    if args.keep is not None and len(args.runs) != 1:
        raise CLIError(f"--keep takes one run, got {len(args.runs)}")
    if args.snapshots and args.keep is None:
        raise CLIError("--snapshots keeps models only with --keep DIR")
    for run in args.runs:  # a difference is a finding, not a failure: the verdict says it, the status does not
        print(f"{run}: {verdict(reproduce(run, args.epochs, args.keep, args.snapshots))}")
    return 0
