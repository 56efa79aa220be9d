"""Checkpoints of a training run, and exact resume (their layout and pointer: :mod:`qcsane.rundir.layout`).

A checkpoint is a folder ``checkpoint_<step>/`` holding the model with its optimisers and
the trainer's state (``state.pt``: step, running episode, the epoch's statistics, the rows
of ``metrics.csv``, every RNG) and the replay buffer (``buffer.npz``). It is written as one
unit (:func:`qcsane.files.atomic_dir`: each file fsynced, the folder renamed into place, the
directory fsynced), then ``checkpoint.json`` is switched to it (atomically, durably), and
only then is the previous checkpoint removed. A folder the pointer names is never modified:
a crash or a power cut at any moment leaves the pointer at a whole checkpoint.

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
from qcsane.files import atomic_dir, atomic_write_json, git_commit, remove_tmp, verify_dir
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
) -> None:
    """Write a new checkpoint folder as one unit, switch the pointer to it, then remove the older ones.

    ``buffer`` is anything with ``save(file)``; the pointer records the config and code that trained.
    """
    blob = io.BytesIO()
    torch.save({"model": model_state, "trainer": state.to_dict(act_dim)}, blob)
    name = checkpoint_name(run_dir, state.t)
    atomic_dir(run_dir / name, {BUFFER: buffer.save, STATE: lambda fh: fh.write(blob.getvalue())})
    # the pointer also records what trained (config, code): a resume and `sweep status` trust it, not config.json
    pointer = {"folder": name, "step": state.t, "config": config.to_dict(), "git_commit": git_commit()}
    atomic_write_json(run_dir / POINTER, pointer)
    for old in list(run_dir.iterdir()):
        if old.name != name and is_checkpoint(old):
            shutil.rmtree(old, ignore_errors=True)
    remove_tmp(run_dir)  # what interrupted writes left behind


@dataclass(frozen=True)
class Restored:
    """What a checkpoint holds: the model's state, the trainer's, and where the replay buffer is."""

    model_state: dict[str, Any]
    state: TrainerState
    buffer: Path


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
        return Restored(record["model"], TrainerState.from_dict(record["trainer"]), where.buffer)
    except Exception as exc:
        raise TrainingError(f"cannot resume from {run_dir}: checkpoint unreadable ({exc})") from exc
