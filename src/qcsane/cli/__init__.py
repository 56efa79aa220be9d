"""The ``qcsane`` command line: one module per group of subcommands; the only place with argparse."""

from __future__ import annotations

import argparse
import contextlib
import errno
import os
import re
import signal
import sys
import traceback

from qcsane.cli import attack, bench, energy, evaluate, export, reference, report, studies, sweep, train, zoo
from qcsane.errors import ABORTED_STATUS, Aborted, QcsaneError, Terminated
from qcsane.files import git_commit
from qcsane.signals import STOP_SIGNALS, exit_status
from qcsane.version import __version__

DESCRIPTION = (
    "QC_SANE: soft actor-critic with an ensemble of population-coded spiking actors, quantile "
    "critics and SELU-normalised networks, for robust continuous control on Gymnasium environments. "
    "Train, evaluate, and run the paper's robustness and sensitivity studies."
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="qcsane", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"qcsane {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the traceback of every error")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in (train, evaluate, bench, studies, attack, sweep, report, energy, export, reference, zoo):
        module.register(sub)
    _exact_flags(parser)
    return parser


def _exact_flags(parser: argparse.ArgumentParser) -> None:
    """No prefix matching anywhere: `--steps` must not be taken for `--steps-per-epoch`."""
    parser.allow_abbrev = False
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in set(action.choices.values()):
                _exact_flags(child)


ENVIRONMENT_FAULTS = {errno.ENOSPC, errno.EFBIG, errno.EROFS, errno.EDQUOT, errno.EACCES, errno.EPERM}
"""OSErrors of the machine, not of qcsane (a full disk, a file-size limit, a read-only folder): one line, exit 2.
Every write is atomic (files.py), so what was written before is intact."""


def _silence_stdout() -> None:
    """Point stdout at /dev/null: the interpreter's final flush would raise BrokenPipeError again."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


def _in_flags(message: str, parser: argparse.ArgumentParser, command: str) -> str:
    """A library error names keyword arguments (``resume=True``, ``episodes``); on the command line say the flags."""
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices.get(command)
    if sub is None:
        return message
    flags = {s for a in sub._actions for s in a.option_strings}

    def flag(match: re.Match[str]) -> str:
        name = "--" + match.group(1).replace("_", "-")
        return name if name in flags else match.group(0)

    return re.sub(r"\b([a-z_]+)=True\b", flag, message)


def _ignore_further_stops() -> None:
    """Once a stop is handled, the process only exits: more Ctrl-C (a burst of them) would interrupt the
    interpreter's exit handlers (torch's, multiprocessing's) and print "Exception ignored in atexit"."""
    for signum in STOP_SIGNALS:
        with contextlib.suppress(ValueError, OSError):  # not the main thread: nothing to install
            signal.signal(signum, signal.SIG_IGN)


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand. Bad input: one line on stderr, exit 2. A bug: its traceback, exit 1."""
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # what commands.log records
    git_commit()  # read before the command runs: what it records is the code it loaded, not a later commit
    try:
        if getattr(args, "portable", None) or train.recorded_portable(args):  # before torch loads: it reads the pins
            from qcsane.portable import enter

            enter()
        status = int(args.func(args) or 0)
        if status in (exit_status(signal.SIGINT), exit_status(signal.SIGTERM)) and argv is None:
            _ignore_further_stops()
        return status
    except QcsaneError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"qcsane {args.command}: error: {_in_flags(str(exc), parser, args.command)}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `qcsane info RUN | head`: the reader left; nothing to say, and nowhere to say it
        _silence_stdout()
        return 128 + signal.SIGPIPE
    except OSError as exc:
        if exc.errno not in ENVIRONMENT_FAULTS:
            raise
        if args.debug:
            traceback.print_exc()
        where = f" ({exc.filename})" if exc.filename else ""
        print(
            f"qcsane {args.command}: error: {exc.strerror or exc}{where}; what was written before is intact",
            file=sys.stderr,
        )
        return 2
    except Aborted as exc:  # a second signal: not the status of a saved stop, so a scheduler tells them apart
        if argv is None:
            _ignore_further_stops()
        print(f"qcsane {args.command}: {exc.message}", file=sys.stderr)
        return ABORTED_STATUS
    except KeyboardInterrupt as exc:  # Ctrl-C (130) or, for a sweep, SIGTERM (143), as a shell reports them
        if argv is None:  # the process's own command line (a caller passing argv keeps its handlers)
            _ignore_further_stops()
        print(f"qcsane {args.command}: interrupted", file=sys.stderr)
        return exit_status(exc.signum if isinstance(exc, Terminated) else signal.SIGINT)
    except Exception as exc:  # noqa: BLE001 - anything else is a bug: show where it happened
        traceback.print_exc()
        print(
            f"qcsane {args.command}: unexpected error (a bug; please report it with the traceback): {exc!r}",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
