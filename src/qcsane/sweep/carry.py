"""Unfinished trials carried across machines that keep nothing but the repository.

A trial longer than a machine's session (QC_SANE at 100,000 HalfCheetah steps is about four hours of
a core) never finishes where each session starts on a bare machine. ``qcsane sweep collect SPEC DEST
--carry CARRY`` copies each unfinished trial's resume set into ``CARRY/<env>/<variant>/seed<N>/``: its
latest checkpoint folder (buffer, state and manifest, verified first), ``checkpoint.json``,
``config.json``, ``trial.json``, ``metrics.csv`` and ``model_best.pt``; not the snapshots (``qcsane
reproduce RUN --keep DIR --snapshots`` retrains them bit for bit on the same CPU kind), not TensorBoard.
``qcsane sweep restore SPEC CARRY`` puts them back into the sweep's directory, where the sweep resumes
them exactly. A carried set of a trial that is done since is removed from CARRY, and an older
checkpoint folder of a carried trial is replaced by the newer one: CARRY holds only what resumes.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

from qcsane.files import atomic_write_bytes, fsync_dir, verify_dir
from qcsane.rundir.layout import CONFIG, METRICS, MODEL_BEST, POINTER, is_checkpoint, latest
from qcsane.rundir.lock import RunLock, lock_state
from qcsane.sweep.spec import Spec
from qcsane.sweep.trial import STATE, trial_status

FILES = (CONFIG, STATE, METRICS, MODEL_BEST)
"""Besides the checkpoint and its pointer, what a resumed trial needs of its directory."""


@dataclass
class Carried:
    """What one carry did: the trials carried (with their step) and those removed as done."""

    carried: list[tuple[str, int]] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)


def _copy(src: Path, dst: Path) -> None:
    if dst.is_file() and dst.read_bytes() == src.read_bytes():
        return
    atomic_write_bytes(dst, src.read_bytes())


def _copy_set(src: Path, dst: Path, folder: str) -> None:
    """The checkpoint folder first, the other files next, the pointer last: a crash leaves the old set whole."""
    dst.mkdir(parents=True, exist_ok=True)
    target = dst / folder
    if not target.is_dir():
        tmp = dst / f".{folder}.carry.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src / folder, tmp)
        verify_dir(tmp)
        tmp.rename(target)
        fsync_dir(dst)
    for name in FILES:
        if (src / name).is_file():
            _copy(src / name, dst / name)
    _copy(src / POINTER, dst / POINTER)
    for old in dst.iterdir():  # an older carried checkpoint: the pointer no longer names it
        if is_checkpoint(old) and old.name != folder:
            shutil.rmtree(old)


def carry(spec: Spec, dest: str | Path) -> Carried:
    """Copy every unfinished trial's resume set into ``dest``; remove the sets of trials done since."""
    dest, done = Path(dest), Carried()
    if dest.resolve() == spec.out.resolve():
        raise ValueError(f"{dest} is the sweep's own directory: --carry copies out of it")
    for trial in spec.trials():
        status, _ = trial_status(spec, trial)
        run_dir, kept = spec.out / trial.dir, dest / trial.dir
        if status == "done":
            if kept.is_dir():
                shutil.rmtree(kept)
                done.removed.append(trial.dir)
            continue
        where = latest(run_dir) if run_dir.is_dir() else None
        if where is None or status == "running" and lock_state(run_dir)[0] == "live":
            continue  # nothing to resume from, or a checkpoint still being written: the next carry takes it
        verify_dir(where.folder)  # a damaged checkpoint is never carried
        _copy_set(run_dir, kept, where.folder.name)
        done.carried.append((trial.dir, where.step))
    return done


def restore(spec: Spec, src: str | Path) -> list[tuple[str, int]]:
    """Put each carried set of ``src`` back into the sweep's directory where that trial is not further along
    (and not running); returns the (trial, step) restored."""
    src, restored = Path(src), []
    if not src.is_dir():
        raise ValueError(f"no carried trials at {src}")
    for trial in spec.trials():
        kept, run_dir = src / trial.dir, spec.out / trial.dir
        carried = latest(kept) if (kept / POINTER).is_file() else None
        if carried is None:
            continue
        here = latest(run_dir) if run_dir.is_dir() else None
        if trial_status(spec, trial)[0] in ("done", "running") or (here is not None and here.step >= carried.step):
            continue
        verify_dir(carried.folder)
        with RunLock(run_dir):  # no trainer starts on it half copied
            _copy_set(kept, run_dir, carried.folder.name)
        restored.append((trial.dir, carried.step))
    return restored
