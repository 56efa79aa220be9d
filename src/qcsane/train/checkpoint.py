"""Checkpoints of a training run, and exact resume.

A checkpoint folder ``checkpoint_<step>/`` holds the model with its optimisers
(``state.pt``), the trainer's state (step, running episode, the epoch's statistics, every
RNG) and the replay buffer; it is written whole before ``checkpoint.json`` points at it,
so a crash leaves the previous checkpoint usable. Resume rebuilds the running episode by
resetting the environment with that episode's seed and replaying its actions.
"""

from __future__ import annotations

import io
import json
import random
import shutil
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from qcsane.errors import TrainingError
from qcsane.files import atomic_write_bytes, atomic_write_json, git_commit
from qcsane.seeds import SeedStream, derive_seed

if TYPE_CHECKING:
    from qcsane.train.loop import Trainer

STATE_FORMAT = 1


def run_info(trainer: Trainer) -> dict[str, Any]:
    """What ``config.json`` records: the config, the environment's spaces, the runtime and provenance."""
    from qcsane import __version__

    return {
        "config": trainer.config.to_dict(),
        "env": trainer.agent.spec.to_dict(),
        "runtime": trainer.agent.runtime.to_dict(),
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
        "episode_actions": np.array(t.episode_actions, dtype=np.float32).reshape(-1, t.agent.spec.act_dim),
        "ep_ret": t.ep_ret,
        "ep_len": t.ep_len,
        "obs": np.asarray(t.obs),
        "rows": t.rows,
        "epoch_sums": {k: float(v) for k, v in t.sums.items()},
        "epoch_updates": t.n_updates,
        "epoch_train_returns": list(t.train_returns),
        "best_return": t.best_return,
        "elapsed": t.elapsed,
        "rng": {
            "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "numpy": np.random.get_state(),
            "python": random.getstate(),
            "sample": t.sample_rng.bit_generator.state,
            "action_space": t.env.action_space.np_random.bit_generator.state,
        },
    }


def save(t: Trainer) -> None:
    """Write model, trainer state and buffer into a new folder, then switch the pointer to it."""
    assert t.run_dir is not None
    folder = t.run_dir / f"checkpoint_{t.t:09d}"
    folder.mkdir(parents=True, exist_ok=True)
    t.buffer.save(folder / "buffer.npz")
    buf = io.BytesIO()
    torch.save({"model": t.agent.model_state(), "trainer": _trainer_state(t)}, buf)
    atomic_write_bytes(folder / "state.pt", buf.getvalue())
    atomic_write_json(t.run_dir / "checkpoint.json", {"folder": folder.name, "step": t.t})
    for old in t.run_dir.glob("checkpoint_*"):
        if old.name != folder.name:
            shutil.rmtree(old, ignore_errors=True)


def load(t: Trainer) -> None:
    """Restore the trainer (and its model) from the run directory's last checkpoint."""
    assert t.run_dir is not None
    pointer = t.run_dir / "checkpoint.json"
    if not pointer.exists():
        raise TrainingError(f"cannot resume: no checkpoint in {t.run_dir}")
    try:
        folder = t.run_dir / json.loads(pointer.read_text())["folder"]
        state = torch.load(folder / "state.pt", map_location="cpu", weights_only=False)
        t.agent.load_model_state(state["model"])
        t.buffer.load(folder / "buffer.npz")
    except Exception as exc:
        raise TrainingError(f"cannot resume from {t.run_dir}: checkpoint unreadable ({exc})") from exc
    t.buffer.normalizer = t.agent.normalizer
    ts = state["trainer"]
    t.t, t.episode, t.rows = ts["t"], ts["episode"], ts["rows"]
    t.best_return, t.elapsed = ts["best_return"], ts["elapsed"]
    t.sums, t.n_updates = dict(ts["epoch_sums"]), ts["epoch_updates"]
    t.train_returns = list(ts["epoch_train_returns"])
    rng = ts["rng"]
    torch.set_rng_state(rng["torch"])
    if rng["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    t.sample_rng.bit_generator.state = rng["sample"]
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
    t.env.action_space.np_random.bit_generator.state = rng["action_space"]
    t.logger.resume(t.rows, t.t)
