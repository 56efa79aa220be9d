"""The layout of a run directory, and its readers: the one place that names its files.

A run directory holds ``config.json`` (what it trains), ``metrics.csv`` (one row per epoch),
``model_best.pt`` and ``model_last.pt`` (sealed: :mod:`qcsane.files`), ``models/`` (the
snapshots, ``model_<step>.pt``), the latest checkpoint folder ``checkpoint_<step>/`` that
``checkpoint.json`` points to, and ``run.lock`` / ``run.lease`` (:mod:`qcsane.rundir.lock`).
Training writes it (:mod:`qcsane.train`); sweeps, studies and deployment read it through
this module, so none of them depends on the trainer.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from qcsane.config import Config
from qcsane.errors import TrainingError
from qcsane.files import is_tmp

CONFIG = "config.json"
METRICS = "metrics.csv"
MODEL_BEST, MODEL_LAST = "model_best.pt", "model_last.pt"
SNAPSHOTS = "models"
"""The folder of a run's snapshots (``model_<step>.pt``, one per epoch when kept)."""
POINTER = "checkpoint.json"
BUFFER, STATE = "buffer.npz", "state.pt"
CHECKPOINT_PREFIX = "checkpoint_"
"""Checkpoint folders are named ``checkpoint_<step>`` (``.<k>`` appended when that name is taken)."""


def snapshot(run_dir: str | Path, step: int) -> Path:
    """The path of the snapshot taken at ``step``."""
    return Path(run_dir) / snapshot_name(step)


def snapshot_name(step: int) -> str:
    """A snapshot's path relative to its run directory."""
    return f"{SNAPSHOTS}/model_{step:09d}.pt"


@dataclass(frozen=True)
class Checkpoint:
    """Where a run's latest checkpoint is and the step it was taken at."""

    folder: Path
    step: int

    @property
    def buffer(self) -> Path:
        return self.folder / BUFFER

    @property
    def state(self) -> Path:
        return self.folder / STATE


def checkpoint_name(run_dir: Path, step: int) -> str:
    """A free folder name for a checkpoint at ``step`` (an existing folder, perhaps the live one, is never reused)."""
    name = base = f"{CHECKPOINT_PREFIX}{step:09d}"
    k = 0
    while (run_dir / name).exists():
        k += 1
        name = f"{base}.{k}"
    return name


def is_checkpoint(path: Path) -> bool:
    """Whether ``path`` (in a run directory) is a checkpoint folder, the live one or one left by a crash."""
    return path.name.startswith(CHECKPOINT_PREFIX) and path.is_dir()


def latest(run_dir: str | Path) -> Checkpoint | None:
    """The checkpoint ``checkpoint.json`` names, or None when the run has none (or an unreadable pointer)."""
    pointer = Path(run_dir) / POINTER
    try:
        where = json.loads(pointer.read_text())
        return Checkpoint(Path(run_dir) / str(where["folder"]), int(where["step"]))
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise TrainingError(f"{pointer} is unreadable ({exc})") from exc


def trained_config(run_dir: str | Path) -> Config | None:
    """The config the run's latest checkpoint trained with (None: no checkpoint, or one from before it was recorded)."""
    pointer = Path(run_dir) / POINTER
    try:
        recorded = json.loads(pointer.read_text()).get("config")
    except FileNotFoundError:
        return None
    except (OSError, ValueError, AttributeError) as exc:
        raise TrainingError(f"{pointer} is unreadable ({exc})") from exc
    return None if recorded is None else Config.from_dict(recorded)


def has_files(folder: Path, keep: tuple[str, ...]) -> bool:
    """Whether ``folder`` holds anything but ``keep`` and what interrupted writes left (temporary files)."""
    return folder.exists() and any(p.name not in keep and not is_tmp(p.name) for p in folder.iterdir())


def clear(folder: Path, keep: tuple[str, ...]) -> None:
    """Delete a run directory's contents but ``keep`` (the lock this process holds, the caller's files)."""
    for p in folder.iterdir():
        if p.name in keep:
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
