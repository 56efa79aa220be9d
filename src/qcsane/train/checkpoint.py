"""Checkpoints of a training run, and exact resume; the one reader of their layout.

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
import json
import random
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from qcsane.config import Config
from qcsane.errors import TrainingError
from qcsane.files import atomic_dir, atomic_write_json, git_commit, remove_tmp, verify_dir
from qcsane.seeds import SeedStream, derive_seed

if TYPE_CHECKING:
    from qcsane.train.loop import Trainer

STATE_FORMAT = 1
POINTER = "checkpoint.json"
BUFFER, STATE = "buffer.npz", "state.pt"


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


def run_info(trainer: Trainer) -> dict[str, Any]:
    """What ``config.json`` records: the config, the environment's spaces, the runtime and provenance."""
    from qcsane import __version__

    return {
        "config": trainer.config.to_dict(),
        "env": trainer.model.spec.to_dict(),
        "runtime": trainer.model.runtime.to_dict(),
        "qcsane_version": __version__,
        "torch_version": torch.__version__,
        "git_commit": git_commit(),
        "observation_space": str(trainer.env.observation_space),
        "action_space": str(trainer.env.action_space),
    }


def _trainer_state(t: Trainer) -> dict[str, Any]:
    return {
        "format": STATE_FORMAT,
        "t": t.t,
        "episode": t.episode,
        "episode_actions": np.array(t.episode_actions, dtype=np.float32).reshape(-1, t.model.spec.act_dim),
        "ep_ret": t.ep_ret,
        "ep_len": t.ep_len,
        "obs": np.asarray(t.obs),
        "rows": t.rows,
        "epoch_sums": {k: float(v) for k, v in t.sums.items()},
        "epoch_updates": t.n_updates,
        "epoch_train_returns": list(t.train_returns),
        "best_return": t.best_return,
        "elapsed": t.elapsed,
        "rng": rng_state(t),
    }


def rng_state(t: Trainer) -> dict[str, Any]:
    """Every random stream a run draws from: the process's (torch, CUDA, NumPy, Python) and the trainer's own."""
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "sample": t.sample_rng.bit_generator.state,
        "action_space": t.env.action_space.np_random.bit_generator.state,
    }


def set_rng_state(t: Trainer, rng: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` captured."""
    torch.set_rng_state(rng["torch"])
    if rng["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    t.sample_rng.bit_generator.state = rng["sample"]
    t.env.action_space.np_random.bit_generator.state = rng["action_space"]


def _free_name(run_dir: Path, step: int) -> str:
    name = base = f"checkpoint_{step:09d}"
    k = 0
    while (run_dir / name).exists():  # a folder of this step exists (perhaps the live one): never touch it
        k += 1
        name = f"{base}.{k}"
    return name


def save(t: Trainer) -> None:
    """Write a new checkpoint folder as one unit, switch the pointer to it, then remove the older ones."""
    assert t.run_dir is not None
    if t.lock is not None:
        t.lock.check()
    state = io.BytesIO()
    torch.save({"model": t.model.model_state(), "trainer": _trainer_state(t)}, state)
    name = _free_name(t.run_dir, t.t)
    atomic_dir(t.run_dir / name, {BUFFER: t.buffer.save, STATE: lambda fh: fh.write(state.getvalue())})
    # the pointer also records what trained (config, code): a resume and `sweep status` trust it, not config.json
    pointer = {"folder": name, "step": t.t, "config": t.config.to_dict(), "git_commit": git_commit()}
    atomic_write_json(t.run_dir / POINTER, pointer)
    for old in t.run_dir.glob("checkpoint_*"):
        if old.name != name and old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
    remove_tmp(t.run_dir)  # what interrupted writes left behind


def load(t: Trainer) -> None:
    """Restore the trainer (and its model) from the run directory's last checkpoint."""
    assert t.run_dir is not None
    where = latest(t.run_dir)
    if where is None:
        raise TrainingError(f"cannot resume: no checkpoint in {t.run_dir}")
    trained = trained_config(t.run_dir)
    changed = trained.differences(t.config) if trained is not None else []
    if changed:
        raise TrainingError(
            f"cannot resume {t.run_dir}: its config.json differs from the config it trained with: "
            f"{', '.join(changed)}; restore it (only the budget may grow)"
        )
    try:
        verify_dir(where.folder)  # every file against the SHA-256 written with it
        state = torch.load(where.state, map_location="cpu", weights_only=False)
        t.model.load_model_state(state["model"])
        t.buffer.load(where.buffer)
    except Exception as exc:
        raise TrainingError(f"cannot resume from {t.run_dir}: checkpoint unreadable ({exc})") from exc
    ts = state["trainer"]
    t.t, t.episode, t.rows = ts["t"], ts["episode"], ts["rows"]
    t.best_return, t.elapsed = ts["best_return"], ts["elapsed"]
    t.sums, t.n_updates = dict(ts["epoch_sums"]), ts["epoch_updates"]
    t.train_returns = list(ts["epoch_train_returns"])
    rng = ts["rng"]
    set_rng_state(t, rng)
    # Rebuild the running episode: same reset seed, same actions (MuJoCo is deterministic).
    obs = t.env.reset(seed=derive_seed(t.config.seed, SeedStream.TRAIN_EPISODE, t.episode))[0]
    for a in ts["episode_actions"]:
        obs = t.env.step(a)[0]
    if not np.array_equal(np.asarray(obs), ts["obs"]):
        raise TrainingError(
            "cannot resume: replaying the episode did not reproduce the saved observation "
            "(is the environment deterministic given its reset seed?)"
        )
    t.obs, t.episode_actions = obs, list(ts["episode_actions"])
    t.ep_ret, t.ep_len = ts["ep_ret"], ts["ep_len"]
    t.env.action_space.np_random.bit_generator.state = rng["action_space"]  # after the replay's steps
    t.saved_at = t.t
    t.logger.resume(t.rows, t.t)
