"""One writer per run directory: a lock file that names its holder (pid, host, start time).

Training holds the lock for its lifetime, and a sweep holds it over a trial's training and
studies. A lock left behind by a dead process on this host is detected (its pid is gone,
or belongs to a process that started later) and taken over; a lock held by a live process,
or by any process on another host, is refused with a message naming the holder. The lock
is re-entrant within one process (a sweep's trial, then the Trainer inside it).
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path
from typing import Any

from qcsane.errors import TrainingError

LOCK_NAME = "run.lock"
_HELD: dict[str, int] = {}  # lock path -> re-entry count, for this process


class RunDirLocked(TrainingError):
    """Another process is writing the run directory."""

    def __init__(self, run_dir: Path, holder: dict[str, Any]) -> None:
        self.run_dir, self.holder = run_dir, holder
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(holder.get("time", 0))))
        super().__init__(
            f"run directory {run_dir} is in use by pid {holder.get('pid')} on {holder.get('host')} "
            f"(since {since}); wait for it to finish or stop it first"
        )


def _process_start(pid: int) -> str | None:
    """The kernel's start time of ``pid`` (Linux), which tells a reused pid from the holder."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def _me() -> dict[str, Any]:
    pid = os.getpid()
    return {"pid": pid, "host": socket.gethostname(), "start": _process_start(pid), "time": time.time()}


def holder_of(run_dir: Path) -> dict[str, Any] | None:
    """The live holder of ``run_dir``'s lock, or None when it is free (or its holder is dead)."""
    try:
        holder = json.loads((Path(run_dir) / LOCK_NAME).read_text())
    except (OSError, ValueError):
        return None
    if holder.get("host") != socket.gethostname():
        return holder  # cannot check a process on another host: assume it lives
    pid = int(holder.get("pid", -1))
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        return holder
    start = holder.get("start")
    if start is not None and _process_start(pid) not in (None, start):
        return None  # the pid was reused by a later process
    return holder


class RunLock:
    """``with RunLock(dir):`` or ``acquire()`` / ``release()``; the directory is created if needed."""

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self.held = False

    def acquire(self) -> RunLock:
        if self.held:
            return self
        key = str(self.path.resolve())
        if _HELD.get(key):
            _HELD[key] += 1
            self.held = True
            return self
        self.run_dir.mkdir(parents=True, exist_ok=True)
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = holder_of(self.run_dir)
                if holder is not None:
                    raise RunDirLocked(self.run_dir, holder) from None
                self._take_over_stale()
                continue
            with os.fdopen(fd, "w") as fh:
                json.dump(_me(), fh)
            _HELD[key] = 1
            self.held = True
            return self
        raise TrainingError(f"could not lock {self.run_dir}: its lock file keeps changing")

    def _take_over_stale(self) -> None:
        # rename first: of two processes taking over the same stale lock, only one rename succeeds
        stale = self.path.with_name(f".{LOCK_NAME}.stale.{os.getpid()}")
        try:
            os.replace(self.path, stale)
        except FileNotFoundError:
            return
        stale.unlink(missing_ok=True)

    def release(self) -> None:
        if not self.held:
            return
        self.held = False
        key = str(self.path.resolve())
        _HELD[key] -= 1
        if _HELD[key] == 0:
            del _HELD[key]
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
