"""``qcsane sweep SPEC`` (run the trials not yet done) and ``qcsane sweep status SPEC``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qcsane.cli.common import CLIError, record_command

if TYPE_CHECKING:
    from qcsane.sweep.spec import Spec

NOT_FINISHED = 3
"""Exit status of a sweep that ended with trials failed, pending or running elsewhere."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        usage="qcsane sweep [status|collect|restore] SPEC [DEST] [--backend local|ray] [--ray-address ADDR] "
        "[--workers K] [--dry-run] [--smoke] [--json]",
        help="run a YAML sweep of trials (train + studies) here or on a Ray cluster; 'sweep status SPEC'; "
        "'sweep collect SPEC DEST'",
        description="Run every trial of SPEC that is not done: finished trials are skipped, interrupted ones "
        "resume from their checkpoint, failed ones are retried (spec key retries) and then reported. "
        "'qcsane sweep status SPEC' counts done / running / failed / pending trials. 'qcsane sweep collect "
        "SPEC DEST' copies the done trials' small files (results, records, plots; no models, checkpoints or "
        "logs) into DEST with the same layout, writing only new or changed files. Exit status (all three): "
        f"0 when every trial is done, whoever trained it; {NOT_FINISHED}: some are not (collect: or the zoo "
        "refused one, named).",
    )
    p.add_argument(
        "words",
        nargs="+",
        metavar="[status|collect|restore] SPEC [DEST]",
        help="the spec file, after 'status' for counts; after 'collect', then the folder to copy into",
    )
    p.add_argument("--backend", choices=["local", "ray"], default="local", help="where trials run (default local)")
    p.add_argument("--ray-address", help="join this Ray cluster (default: start Ray on 127.0.0.1)")
    p.add_argument("--workers", type=int, help="trials at a time (default: cores / resources.cpus)")
    p.add_argument("--dry-run", action="store_true", help="print the trials (settings, directory, status) only")
    p.add_argument("--smoke", action="store_true", help="use the spec's smoke form (tiny budgets)")
    p.add_argument("--json", action="store_true", help="print the final status as one JSON object")
    p.add_argument(
        "--portable",
        action="store_true",
        default=None,
        help="pin every kernel family to AVX2 in this sweep's processes (needed by a spec whose runtime says "
        "portable: true; local backend)",
    )
    p.add_argument(
        "--zoo", help="collect: also add each done trial's best model to this trained-agent folder (qcsane zoo)"
    )
    p.add_argument(
        "--carry",
        help="collect: also copy each unfinished trial's checkpoint (what resumes it) into this folder, for a "
        "machine that keeps nothing but the repository; 'qcsane sweep restore SPEC CARRY' puts them back",
    )
    p.set_defaults(func=cmd_sweep)


def _words(args: argparse.Namespace) -> tuple[str, str, str | None]:
    """(mode, spec, dest): mode "run", "status" or "collect"; dest only for collect."""
    words = args.words
    if words[0] == "status":
        if len(words) != 2:
            raise CLIError("usage: qcsane sweep status SPEC")
        return "status", words[1], None
    if words[0] in ("collect", "restore"):
        if len(words) != 3:
            raise CLIError(f"usage: qcsane sweep {words[0]} SPEC {'DEST' if words[0] == 'collect' else 'CARRY'}")
        return words[0], words[1], words[2]
    if len(words) != 1:
        raise CLIError(f"one spec file expected, got {' '.join(words)}")
    return "run", words[0], None


def _shown(path: Any) -> str:
    """A path as the user would type it: relative to the working directory when inside it."""
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def _print_counts(obj: dict[str, Any], out: str) -> None:
    print(
        f"{obj['done']} done, {obj['running']} running, {obj['failed']} failed, {obj['pending']} pending "
        f"({len(obj['trials'])} trials in {out})"
    )
    for t in obj["trials"]:
        if t["status"] == "failed":
            print(f"  failed: {t['dir']}: {t['error']}")


def cmd_sweep(args: argparse.Namespace) -> int:
    from qcsane.sweep import load_spec, run_sweep
    from qcsane.sweep.trial import sweep_status, trial_status

    mode, path, dest = _words(args)
    spec = load_spec(path, smoke=args.smoke)
    status_only = mode == "status"
    if mode == "collect":
        return _collect(spec, dest or "", args)
    if args.zoo or args.carry:
        raise CLIError("--zoo and --carry are for 'qcsane sweep collect SPEC DEST'")
    if mode == "restore":
        from qcsane.sweep.carry import restore

        try:
            back = restore(spec, dest or "")
        except ValueError as exc:
            raise CLIError(str(exc)) from exc
        for trial, step in back:
            print(f"restored {trial} (checkpoint of step {step})")
        print(f"{len(back)} trials restored into {_shown(spec.out)}; 'qcsane sweep {path}' resumes them")
        return 0
    if status_only or args.dry_run:
        if args.dry_run and not status_only:
            for t in spec.trials():
                settings = " ".join(f"{k}={v}" for k, v in t.settings.items())
                print(f"{trial_status(spec, t)[0]:8s} {t.dir}  [{settings}; {t.total_steps} steps]")
        obj = sweep_status(spec)
        print(json.dumps(obj)) if args.json else _print_counts(obj, _shown(spec.out))
        return _finished(obj)

    def report(o: Any) -> None:
        if not args.json:
            extra = f" (attempts {o.attempts})" if o.attempts > 1 else ""
            why = f": {o.error}" if o.error and o.status != "done" else ""
            print(f"{o.status:8s} {o.trial.dir}{extra}{why}", flush=True)

    record_command(spec.out, args)
    run_sweep(spec, args.backend, args.workers, args.ray_address, report)
    obj = sweep_status(spec)
    print(json.dumps(obj)) if args.json else _print_counts(obj, _shown(spec.out))
    return _finished(obj)


def _collect(spec: Spec, dest: str, args: argparse.Namespace) -> int:
    """Copy the done trials' small files into DEST; 0 when every trial was done, else NOT_FINISHED."""
    from qcsane.sweep.collect import collect

    try:
        got = collect(spec, dest, args.zoo)
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    record_command(dest, args)  # DEST's commands.log says where its runs were copied from
    for name in got.new:
        print(f"new      {name}")
    for name in got.updated:
        print(f"updated  {name}")
    for trial, status in got.not_done:
        print(f"{status:8s} {trial}  (not done: left out)")
    for entry in got.zoo:
        print(f"{'in zoo' if entry.same else 'zoo':8s} {_shown(entry.path)} ({entry.model_bytes:,} bytes of model)")
    for trial in got.zoo_kept:
        print(f"in zoo   {trial} (its models are not in the run directory; the zoo's entry is kept)")
    for trial, why in got.zoo_refused:
        print(f"qcsane sweep collect: warning: {trial} not added to the zoo: {why}", file=sys.stderr)
    if args.carry:
        from qcsane.sweep.carry import carry

        try:
            moved = carry(spec, args.carry)
        except ValueError as exc:
            raise CLIError(str(exc)) from exc
        for trial, step in moved.carried:
            print(f"carried  {trial} (checkpoint of step {step}) to {args.carry}")
        for trial in moved.removed:
            print(f"uncarried {trial} (done)")
    print(
        f"{len(got.new)} new, {len(got.updated)} updated, {len(got.same)} unchanged files in {dest}; "
        f"{len(got.not_done)} trials not done"
    )
    return NOT_FINISHED if got.not_done or got.zoo_refused else 0


def _finished(status: dict[str, Any]) -> int:
    """The exit status of the sweep's final state: 0 when every trial is done (whoever trained it)."""
    return 0 if status["done"] == len(status["trials"]) else NOT_FINISHED
