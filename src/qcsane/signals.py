"""The signals that stop a run or a sweep as Ctrl-C does, and the exit status a shell reports for them.

Ctrl-C (SIGINT) and SIGTERM (kill, a scheduler's preemption, docker stop) both stop
``qcsane train`` after the current step and a local sweep after its workers checkpointed;
the command then exits with 128 + the signal's number (130, 143), as a shell reports a
process that signal stopped.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator
from typing import Any, Protocol

from qcsane.errors import Terminated

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopFlag(Protocol):
    """A graceful-stop request a trainer polls between steps: a ``threading.Event`` in one process,
    a ``multiprocessing`` Event when a sweep's worker runs the trial in a child process."""

    def is_set(self) -> bool: ...


def in_main_thread() -> bool:
    """Python delivers signals to the main thread only, and only it may install handlers."""
    return threading.current_thread() is threading.main_thread()


def exit_status(signum: int) -> int:
    """128 + the signal's number: what a shell reports for a process that signal stopped."""
    return 128 + int(signum)


@contextlib.contextmanager
def on_sigterm(forward: int | None = None) -> Iterator[list[int]]:
    """Within it, SIGTERM raises :class:`Terminated` (a KeyboardInterrupt) as Ctrl-C raises KeyboardInterrupt,
    also where SIGINT is ignored, as for a command a shell script started with ``cmd &``. With ``forward``, it
    sends that signal to this process instead once a handler for it is installed (Ray Tune's graceful stop
    listens to SIGUSR1, and to SIGINT only where SIGINT is not ignored). Yields a list that holds SIGTERM
    once one arrived."""
    received: list[int] = []
    if not in_main_thread():
        yield received
        return

    def handle(signum: int, frame: Any) -> None:
        received.append(signum)
        if forward is None or signal.getsignal(forward) in (signal.SIG_DFL, signal.SIG_IGN, None):
            raise Terminated
        os.kill(os.getpid(), forward)

    previous = signal.signal(signal.SIGTERM, handle)
    try:
        yield received
    finally:
        signal.signal(signal.SIGTERM, previous)
