"""``qcsane sweep SPEC`` (run the trials not yet done) and ``qcsane sweep status SPEC``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from qcsane.cli.common import CLIError, record_command

NOT_FINISHED = 3
"""Exit status of a sweep that ended with trials failed, pending or running elsewhere."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        usage="qcsane sweep [status] SPEC [--backend local|ray] [--ray-address ADDR] [--workers K] "
        "[--dry-run] [--smoke] [--json]",
        help="run a YAML sweep of trials (train + studies) here or on a Ray cluster; 'sweep status SPEC'",
        description="Run every trial of SPEC that is not done: finished trials are skipped, interrupted ones "
        "resume from their checkpoint, failed ones are retried (spec key retries) and then reported. "
        "'qcsane sweep status SPEC' counts done / running / failed / pending trials. Exit status (both): 0 "
        f"when every trial is done, whoever trained it; {NOT_FINISHED}: some are not.",
    )
    p.add_argument("words", nargs="+", metavar="[status] SPEC", help="the spec file, after 'status' for counts")
    p.add_argument("--backend", choices=["local", "ray"], default="local", help="where trials run (default local)")
    p.add_argument("--ray-address", help="join this Ray cluster (default: start Ray on 127.0.0.1)")
    p.add_argument("--workers", type=int, help="trials at a time (default: cores / resources.cpus)")
    p.add_argument("--dry-run", action="store_true", help="print the trials (settings, directory, status) only")
    p.add_argument("--smoke", action="store_true", help="use the spec's smoke form (tiny budgets)")
    p.add_argument("--json", action="store_true", help="print the final status as one JSON object")
    p.set_defaults(func=cmd_sweep)


def _words(args: argparse.Namespace) -> tuple[bool, str]:
    words = args.words
    if words[0] == "status":
        if len(words) != 2:
            raise CLIError("usage: qcsane sweep status SPEC")
        return True, words[1]
    if len(words) != 1:
        raise CLIError(f"one spec file expected, got {' '.join(words)}")
    return False, words[0]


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

    status_only, path = _words(args)
    spec = load_spec(path, smoke=args.smoke)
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


def _finished(status: dict[str, Any]) -> int:
    """The exit status of the sweep's final state: 0 when every trial is done (whoever trained it)."""
    return 0 if status["done"] == len(status["trials"]) else NOT_FINISHED
