"""Files a run writes, durably: a write is done only when it survives a crash or a power cut.

Every file qcsane writes goes through three primitives:

* :func:`atomic_write`: the bytes go to a temporary file beside the target, which is
  fsynced, renamed over the target, and the directory fsynced (SQLite's rule: fsync, rename,
  fsync the directory). A crash at any point leaves the old file or the new one, whole.
* :func:`atomic_dir`: a directory of files made the same way (each file fsynced, the
  directory fsynced, renamed into place, its parent fsynced): a checkpoint is one unit.
* :func:`append_lines`: lines appended to a log and fsynced; a crash can leave the last
  line cut short, which :func:`repair_lines` removes before the next append.

Content identity: a model file is *sealed* (:func:`sealed`: its SHA-256 in a header of the
same file, so the two are written as one), and a directory written by :func:`atomic_dir`
holds ``manifest.json`` with every file's SHA-256. :func:`unseal` and :func:`verify_dir`
check them on every load: a flipped bit is an error naming the file, never another model.

The rename of the first two is :func:`_commit` and the append :func:`_append`: the crash
tests patch these two to stop a process at each write point in turn.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import io
import json
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, BinaryIO

from qcsane.errors import CorruptFileError

TMP_SUFFIX = ".tmp"
"""Temporary files and folders end with this; a crash can leave them behind, and nothing reads them."""


def fsync_dir(path: Path) -> None:
    """Make a directory's entries (a rename, a new file) durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _commit(tmp: Path, path: Path) -> None:
    """Rename the finished (fsynced) ``tmp`` over ``path`` and make the rename durable."""
    os.replace(tmp, path)
    fsync_dir(path.parent)


Fence = Callable[[], None]
"""Called right before a write takes effect (the rename, the append): raises when this process may no longer
write there (it lost its run directory's lease: :meth:`qcsane.rundir.lock.RunLock.check`)."""


def _fenced(fence: Fence | None) -> None:
    if fence is not None:
        fence()


def atomic_write(path: Path, write: Callable[[BinaryIO], Any], fence: Fence | None = None) -> Path:
    """Call ``write`` on a temp file next to ``path``; once complete and fsynced, ``fence`` is asked, then it
    replaces ``path``. A write that fails asks ``fence`` too: a holder whose temporary file another holder
    removed is told it lost the directory, not shown the missing file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent)
    os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes the file private; give it the mode open() would
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        _fenced(fence)
        _commit(Path(tmp), path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            _fenced(fence)
        raise
    return path


MANIFEST = "manifest.json"
"""In a directory written by :func:`atomic_dir`: the SHA-256 of each of its files."""
SEAL = b"QCSANE-SEALED 1\n"
"""The first line of a sealed file; the second is its JSON header (sha256, size), then the payload."""


def sealed(payload: bytes) -> bytes:
    """``payload`` with its SHA-256 in front: a file that carries its own digest."""
    header = json.dumps({"sha256": hashlib.sha256(payload).hexdigest(), "size": len(payload)}).encode()
    return SEAL + header + b"\n" + payload


def unseal(path: Path) -> bytes:
    """The payload of a sealed file, verified (a file written before sealing is returned as it is)."""
    data = Path(path).read_bytes()
    if not data.startswith(SEAL):
        return data
    header, _, payload = data[len(SEAL) :].partition(b"\n")
    try:
        meta = json.loads(header)
        digest, size = str(meta["sha256"]), int(meta["size"])
    except (ValueError, KeyError, TypeError):
        raise CorruptFileError(f"{path}: its integrity header is damaged") from None
    if len(payload) != size or hashlib.sha256(payload).hexdigest() != digest:
        raise CorruptFileError(
            f"{path}: its content does not match the SHA-256 it was written with (a damaged or edited file)"
        )
    return payload


def verify_dir(path: Path) -> None:
    """Check every file of a directory written by :func:`atomic_dir` against its manifest (none: nothing to check)."""
    path = Path(path)
    manifest = path / MANIFEST
    if not manifest.exists():
        return  # written before manifests existed
    try:
        digests = dict(json.loads(manifest.read_text()))
    except (OSError, ValueError, TypeError):
        raise CorruptFileError(f"{manifest} is unreadable") from None
    for name, digest in digests.items():
        if not (path / name).exists():
            raise CorruptFileError(f"{path / name} is missing (listed in {manifest})")
        if file_sha256(path / name) != digest:
            raise CorruptFileError(
                f"{path / name}: its content does not match the SHA-256 in {manifest} (a damaged or edited file)"
            )


def atomic_dir(path: Path, files: dict[str, Callable[[BinaryIO], Any]], fence: Fence | None = None) -> Path:
    """Create the directory ``path`` holding ``files`` (name -> writer) and their :data:`MANIFEST` as one unit;
    ``path`` must not exist. ``fence`` as for :func:`atomic_write`."""
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists: a committed directory is never modified")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=TMP_SUFFIX, dir=path.parent))
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        digests: dict[str, str] = {}
        for name, write in {**files, MANIFEST: lambda fh: fh.write(json_bytes(digests))}.items():
            with open(tmp / name, "wb") as fh:
                write(fh)
                fh.flush()
                os.fsync(fh.fileno())
            if name != MANIFEST:
                digests[name] = file_sha256(tmp / name)
        fsync_dir(tmp)
        _fenced(fence)
        _commit(tmp, path)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):
            _fenced(fence)
        raise
    return path


def append_lines(path: Path, lines: Iterable[str]) -> None:
    """Append whole lines (each without its newline) to ``path`` and fsync them."""
    _append(Path(path), "".join(line + "\n" for line in lines))


def _append(path: Path, text: str) -> None:
    """The one append of the package (the crash tests patch it to cut a write short)."""
    with open(path, "a") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())


def repair_lines(path: Path) -> None:
    """Cut a line that a crash left unfinished (no newline) off the end of ``path``."""
    with open(path, "rb+") as fh:
        data = fh.read()
        if data and not data.endswith(b"\n"):
            fh.truncate(data.rfind(b"\n") + 1)
            fh.flush()
            os.fsync(fh.fileno())


def is_tmp(name: str) -> bool:
    """Whether a file name is one of the temporary files or folders an interrupted write leaves."""
    return name.startswith(".") and name.endswith(TMP_SUFFIX)


def remove_tmp(folder: Path) -> None:
    """Delete what interrupted writes left in ``folder`` (temporary files and folders)."""
    for p in Path(folder).glob(f".*{TMP_SUFFIX}"):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, data: bytes, fence: Fence | None = None) -> Path:
    """Write ``data`` to ``path`` atomically."""
    return atomic_write(path, lambda fh: fh.write(data), fence)


def atomic_write_json(path: Path, obj: Any, fence: Fence | None = None) -> Path:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    return atomic_write_bytes(path, json_bytes(obj), fence)


def earlier_cells(path: Path, same: Callable[[dict[str, Any]], bool]) -> list[dict[str, Any]]:
    """The ``cells`` of a grid study's earlier result at ``path`` when ``same(that result)``, else none:
    what lets a rerun of an interrupted attack or shift grid compute only the missing cells."""
    if not path.exists():
        return []
    previous = json.loads(path.read_text())
    return list(previous["cells"]) if same(previous) else []


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file's content: its identity for caches (a path can hold another model tomorrow)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def json_bytes(obj: Any) -> bytes:
    return (json.dumps(obj, indent=2, default=str) + "\n").encode()


def csv_bytes(rows: list[dict[str, Any]]) -> bytes:
    """All rows as CSV, columns in order of first appearance."""
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, restval="")
    writer.writeheader()
    writer.writerows(rows)
    return text.getvalue().encode()


def write_csv(path: Path, rows: list[dict[str, Any]], fence: Fence | None = None) -> None:
    """All rows, columns in order of first appearance, written atomically."""
    atomic_write_bytes(path, csv_bytes(rows), fence)


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@functools.cache
def git_commit() -> str | None:
    """The commit of the source tree qcsane runs from, if it is a git checkout: read once per process, since a
    process runs the code it loaded, and a commit made while it runs (a long attack, a reproduce of many runs)
    is not the code that computed its later results."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None
