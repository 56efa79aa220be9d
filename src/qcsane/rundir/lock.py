"""One writer per run directory: a kernel lock on this host, a lease across hosts.

* ``run.lock`` is the file the kernel locks (``fcntl.flock``, exclusive, on an open file
  descriptor). The kernel releases it when its holder dies, ``kill -9`` included, so on one
  host the lock is never held twice and never outlives its holder. The file itself is never
  deleted: deleting a lock file that another process has open would let two processes lock
  two different files.
* ``run.lease`` names the holder (pid, host, process start time, a random token) for
  messages and for other hosts. It is written atomically when the lock is taken and its
  ``heartbeat`` is refreshed every :data:`HEARTBEAT_S` seconds by a thread of the holder.
  Another host, whose kernel knows nothing of this host's lock (e.g. NFS without lock
  forwarding), treats a lease whose heartbeat is older than the lease timeout
  (``QCSANE_LEASE_TIMEOUT`` seconds, default :data:`DEFAULT_TIMEOUT_S`) as stale and may
  take over; a fresh one is refused. Without a shared kernel lock two hosts can still race
  for a free directory in the instant between reading and writing the lease: the lease
  narrows that window (the loser sees the winner's token and backs off) but cannot close it.

Only the owner (its token) refreshes or releases the lease. Releasing keeps the holder's identity
in the file, marked ``released`` (a free directory), so a holder that stalled past its lease and
wakes after its successor finished can still say who took over. A holder that finds its lease
taken over (e.g. a suspended machine) stops writing: :meth:`RunLock.check` raises, and every write
to the run directory asks it right before it takes effect (the fence of :mod:`qcsane.files`).
The lock is re-entrant within one process (a sweep's trial, then the Trainer inside it).
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import threading
import time
import uuid
from pathlib import Path
from typing import Any

from qcsane.errors import TrainingError
from qcsane.files import atomic_write_json

LOCK_NAME = "run.lock"
LEASE_NAME = "run.lease"
HEARTBEAT_S = 10.0
"""Seconds between two refreshes of a held lease."""
DEFAULT_TIMEOUT_S = 120.0
"""A lease on another host whose heartbeat is older than this is stale (QCSANE_LEASE_TIMEOUT overrides)."""
_HELD: dict[str, RunLock] = {}  # lock path -> the lock this process holds on it
_GUARD = threading.Lock()


MIN_BEATS = 3
"""A lease timeout must span this many heartbeats: a shorter one makes a live holder look stale."""


def lease_timeout() -> float:
    """The lease timeout in seconds (``QCSANE_LEASE_TIMEOUT``, default 120; at least three heartbeats)."""
    text = os.environ.get("QCSANE_LEASE_TIMEOUT")
    if text is None:
        return DEFAULT_TIMEOUT_S
    try:
        value = float(text)
    except ValueError:
        raise TrainingError(f"QCSANE_LEASE_TIMEOUT must be a number of seconds, got {text!r}") from None
    if not value >= MIN_BEATS * HEARTBEAT_S:  # NaN too
        raise TrainingError(
            f"QCSANE_LEASE_TIMEOUT must be at least {MIN_BEATS * HEARTBEAT_S:g} s ({MIN_BEATS} heartbeats of "
            f"{HEARTBEAT_S:g} s), got {text}: a shorter one would make a live holder look stale"
        )
    return value


def describe(holder: dict[str, Any] | None) -> str:
    """'pid P on HOST (since T, last heartbeat N s ago)', '... released N s ago', or 'another process' when the
    lease names no one (gone, or unreadable)."""
    if not holder or holder.get("pid") in (None, "?"):
        return "another process (its lease names no holder)"
    when = holder.get("since", holder.get("time"))
    since = "" if when is None else time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(when)))
    beat, released = holder.get("heartbeat"), holder.get("released")
    if released is not None:
        age = f", released {time.time() - float(released):.0f} s ago"
    else:
        age = f", last heartbeat {time.time() - float(beat):.0f} s ago" if beat is not None else ""
    return f"pid {holder.get('pid')} on {holder.get('host')} ({'since ' + since if since else 'start unknown'}{age})"


class RunDirLocked(TrainingError):
    """Another process is writing the run directory."""

    def __init__(self, run_dir: Path, holder: dict[str, Any]) -> None:
        self.run_dir, self.holder = run_dir, holder
        super().__init__(
            f"run directory {run_dir} is in use by {describe(holder)}; wait for it to finish or stop it first"
        )


def _process_start(pid: int) -> str | None:
    """The kernel's start time of ``pid`` (Linux), which tells a reused pid from the holder."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def read_lease(run_dir: Path) -> dict[str, Any] | None:
    """The holder a directory's lease names (or an older version's lock file), or None."""
    for name in (LEASE_NAME, LOCK_NAME):  # older versions wrote the holder into run.lock itself
        try:
            holder = json.loads((Path(run_dir) / name).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(holder, dict) and "pid" in holder:
            return holder
    return None


def lock_state(run_dir: Path) -> tuple[str, dict[str, Any] | None]:
    """('free' | 'live' | 'stale', the holder): for status and messages; taking the lock decides.

    On this host a holder is live while its process is (pid and start time); on another host
    while its heartbeat is younger than the lease timeout.
    """
    holder = read_lease(run_dir)
    if holder is None:
        return "free", None
    if holder.get("released") is not None:
        return "free", holder  # its last holder released it (and is named for a successor's messages)
    if str((Path(run_dir) / LOCK_NAME).resolve()) in _HELD:
        return "live", holder
    if holder.get("host") != socket.gethostname():
        beat = float(holder.get("heartbeat", holder.get("time", 0)))
        return ("live" if time.time() - beat < lease_timeout() else "stale"), holder
    pid = int(holder.get("pid", -1))
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return "stale", holder
    except PermissionError:
        return "live", holder
    start = holder.get("start")
    if start is not None and _process_start(pid) not in (None, start):
        return "stale", holder  # the pid was reused by a later process
    return "live", holder


def holder_of(run_dir: Path) -> dict[str, Any] | None:
    """The live holder of ``run_dir``'s lock, or None when it is free or stale."""
    state, holder = lock_state(run_dir)
    return holder if state == "live" else None


class RunLock:
    """``with RunLock(dir):`` or ``acquire()`` / ``release()``; the directory is created if needed."""

    def __init__(self, run_dir: str | Path, heartbeat_s: float | None = None) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self.heartbeat_s = HEARTBEAT_S if heartbeat_s is None else heartbeat_s
        self.held = False
        self.lost: dict[str, Any] | None = None  # the holder that took our lease over
        self._fd: int | None = None
        self._token = ""
        self._count = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _key(self) -> str:
        return str(self.path.resolve())

    def acquire(self) -> RunLock:
        if self.held:
            return self
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with _GUARD:
            owner = _HELD.get(self._key())
            if owner is not None:  # re-entry: this process holds it through another RunLock
                owner._count += 1
                self._owner, self.held = owner, True
                return self
            self._take()
            self._owner, self._count, self.held = self, 1, True
            _HELD[self._key()] = self
        return self

    def _take(self) -> None:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RunDirLocked(self.run_dir, read_lease(self.run_dir) or {}) from None
        try:
            state, holder = lock_state(self.run_dir)
            # we hold this host's lock, so a holder on this host is gone, unless it is an older
            # version that did not take the kernel lock (no token); a fresh lease elsewhere is live
            if state == "live" and holder is not None:
                if holder.get("host") != socket.gethostname() or "token" not in holder:
                    raise RunDirLocked(self.run_dir, holder)
            self._token = uuid.uuid4().hex
            now = time.time()
            pid = os.getpid()
            me = {"pid": pid, "host": socket.gethostname(), "start": _process_start(pid), "since": now}
            self._lease = {**me, "heartbeat": now, "token": self._token}
            atomic_write_json(self.run_dir / LEASE_NAME, self._lease)
            theirs = read_lease(self.run_dir)
            if theirs is not None and theirs.get("token") != self._token:  # another host wrote in between
                raise RunDirLocked(self.run_dir, theirs)
        except BaseException:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
            raise
        self._fd = fd
        self._stop.clear()
        self._thread = threading.Thread(target=self._beat, name=f"qcsane-lease:{self.run_dir}", daemon=True)
        self._thread.start()

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            holder = read_lease(self.run_dir)
            if holder is None or holder.get("token") != self._token:
                self.lost = holder or {}
                return
            try:
                atomic_write_json(self.run_dir / LEASE_NAME, {**self._lease, "heartbeat": time.time()})
            except OSError:
                continue  # a full or flaky disk: try again at the next beat

    def check(self) -> None:
        """Raise if this process's lease was taken over by another: it must not write any more.

        Reads the lease itself (not only what the heartbeat thread saw): a process resumed after a
        stall writes next, before its heartbeat thread wakes.
        """
        owner = getattr(self, "_owner", self)
        if owner.lost is None and owner.held and owner._token:
            holder = read_lease(self.run_dir)
            if holder is None or holder.get("token") != owner._token:
                owner.lost = holder or {}
        if owner.lost is not None:
            raise TrainingError(
                f"lost the lock of {self.run_dir} to {describe(owner.lost)} (this process stalled longer than the "
                "lease timeout); stopping without writing"
            )

    def fence(self) -> None:
        """:meth:`check`, for the write primitives of :mod:`qcsane.files` to ask right before a write takes effect."""
        self.check()

    def release(self) -> None:
        if not self.held:
            return
        self.held = False
        with _GUARD:
            owner = self._owner
            owner._count -= 1
            if owner._count > 0:
                return
            _HELD.pop(owner._key(), None)
            owner._drop()

    def _drop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        holder = read_lease(self.run_dir)
        if holder is not None and holder.get("token") == self._token:  # only the owner releases its lease
            try:  # who held it stays named until a successor writes its own
                atomic_write_json(self.run_dir / LEASE_NAME, {**self._lease, "released": time.time()})
            except OSError:
                (self.run_dir / LEASE_NAME).unlink(missing_ok=True)
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
