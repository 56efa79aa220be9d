"""Checkpoints of a training run, and exact resume (their layout and pointer: :mod:`qcsane.rundir.layout`).

A checkpoint is a folder ``checkpoint_<step>/`` holding the model with its optimisers and
the trainer's state (``state.pt``: step, running episode, the epoch's statistics, the rows
of ``metrics.csv``, every RNG) and the replay buffer (``buffer.npz``). It is written as one
unit (:func:`qcsane.files.atomic_dir`: each file fsynced, the folder renamed into place, the
directory fsynced), then ``checkpoint.json`` is switched to it (atomically, durably), and
only then is the previous checkpoint removed. A folder the pointer names is never modified:
a crash or a power cut at any moment leaves the pointer at a whole checkpoint.

Fencing: the writer asks its lease (``fence``, :meth:`qcsane.rundir.lock.RunLock.check`) right before each
step that takes effect: the folder's rename, the pointer's switch and each deletion; before the switch it
also checks that the pointer still names the checkpoint it last wrote or resumed from (another holder's
pointer means this one lost the run). It deletes only checkpoints it wrote or resumed from, never the one it
just wrote: a holder that stalled past its lease (a suspended machine) and wakes mid-save touches nothing of
the holder that took over. A plain filesystem has no compare-and-swap, so the window between a check and its
step is not zero, but it is that of one rename, not of a pause.

The checkpoint is the truth of a run: on resume ``metrics.csv`` is rewritten from its rows
(so it can never lag or lead it) and TensorBoard events after its step are dropped. Resume
rebuilds the running episode by resetting the environment with that episode's seed and
replaying its actions.
"""

from __future__ import annotations

import io
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from qcsane.config import Config
from qcsane.errors import TrainingError
from qcsane.files import Fence, atomic_dir, atomic_write_json, git_commit, remove_tmp, verify_dir
from qcsane.rundir.layout import (
    BUFFER,
    POINTER,
    STATE,
    checkpoint_name,
    is_checkpoint,
    latest,
    trained_config,
)
from qcsane.train.state import TrainerState


def save(
    run_dir: Path,
    state: TrainerState,
    model_state: dict[str, Any],
    buffer: Any,
    config: Config,
    act_dim: int,
    fence: Fence | None = None,
    owned: set[str] | None = None,
) -> str:
    """Write a new checkpoint folder as one unit, switch the pointer to it, then remove the older ones this
    writer owns; returns the new folder's name.

    ``buffer`` is anything with ``save(file)``; the pointer records the config and code that trained.
    ``owned``: the checkpoint folders this writer wrote or resumed from (the first is the one the pointer
    names now, or none); updated in place to the new one alone.
    """
    ask = fence or (lambda: None)
    owned = set() if owned is None else owned
    blob = io.BytesIO()
    torch.save({"model": model_state, "trainer": state.to_dict(act_dim)}, blob)
    name = checkpoint_name(run_dir, state.t)
    atomic_dir(run_dir / name, {BUFFER: buffer.save, STATE: lambda fh: fh.write(blob.getvalue())}, ask)
    # the pointer also records what trained (config, code): a resume and `sweep status` trust it, not config.json
    pointer = {"folder": name, "step": state.t, "config": config.to_dict(), "git_commit": git_commit()}
    ask()
    current = latest(run_dir)
    if current is not None and current.folder.name not in owned:
        raise TrainingError(
            f"{run_dir / POINTER} names {current.folder.name}, which this process did not write: another process "
            "holds the run now; stopping without writing"
        )
    atomic_write_json(run_dir / POINTER, pointer, ask)
    for old in sorted(owned - {name}):
        ask()
        shutil.rmtree(run_dir / old, ignore_errors=True)
    owned.clear()
    owned.add(name)
    remove_tmp(run_dir)  # what interrupted writes left behind
    ask()  # a stall between the last check and its step ends here: the run goes on only under the lease
    return name


def remove_orphans(run_dir: Path, fence: Fence) -> None:
    """Delete the checkpoint folders the pointer does not name (a crash between a folder's rename and the pointer's
    switch, or before the deletion, leaves them), and temporary files: by the holder that resumes, under its lease."""
    where = latest(run_dir)
    for old in sorted(run_dir.iterdir()):
        if is_checkpoint(old) and (where is None or old.name != where.folder.name):
            fence()
            shutil.rmtree(old, ignore_errors=True)
    remove_tmp(run_dir)


@dataclass(frozen=True)
class Restored:
    """What a checkpoint holds: the model's state, the trainer's, and where the replay buffer is."""

    model_state: dict[str, Any]
    state: TrainerState
    buffer: Path
    folder: str
    """The checkpoint folder's name (the resuming writer owns it from then on)."""


def load(run_dir: Path, config: Config) -> Restored:
    """Read the run directory's last checkpoint, verified (every file's SHA-256) and checked against ``config``
    (the config the run is resumed with must be the one it trained with; only the budget may grow)."""
    where = latest(run_dir)
    if where is None:
        raise TrainingError(f"cannot resume: no checkpoint in {run_dir}")
    trained = trained_config(run_dir)
    changed = trained.differences(config) if trained is not None else []
    if changed:
        raise TrainingError(
            f"cannot resume {run_dir}: its config.json differs from the config it trained with: "
            f"{', '.join(changed)}; restore it (only the budget may grow)"
        )
    try:
        verify_dir(where.folder)  # every file against the SHA-256 written with it
        record = torch.load(where.state, map_location="cpu", weights_only=False)
        return Restored(record["model"], TrainerState.from_dict(record["trainer"]), where.buffer, where.folder.name)
    except Exception as exc:
        raise TrainingError(f"cannot resume from {run_dir}: checkpoint unreadable ({exc})") from exc
