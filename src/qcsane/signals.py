"""The signals that stop a run or a sweep as Ctrl-C does, and the exit status a shell reports for them.

Ctrl-C (SIGINT) and SIGTERM (kill, a scheduler's preemption, docker stop) both stop
``qcsane train`` after the current step and a local sweep after its workers checkpointed;
the command then exits with 128 + the signal's number (130, 143), as a shell reports a
process that signal stopped.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

from qcsane.errors import Terminated

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def in_main_thread() -> bool:
    """Python delivers signals to the main thread only, and only it may install handlers."""
    return threading.current_thread() is threading.main_thread()


def exit_status(signum: int) -> int:
    """128 + the signal's number: what a shell reports for a process that signal stopped."""
    return 128 + int(signum)


@contextlib.contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """Within it, SIGTERM raises :class:`Terminated` (a KeyboardInterrupt) as Ctrl-C raises KeyboardInterrupt;
    also where SIGINT is ignored, as for a command a shell script started with ``cmd &``."""
    if not in_main_thread():
        yield
        return

    def interrupt(signum: int, frame: Any) -> None:
        raise Terminated

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
