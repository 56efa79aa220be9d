"""What a resume restores besides the model and the replay buffer: one record, saved and loaded whole.

The trainer keeps its run's progress in a :class:`TrainerState` (``trainer.state``); the checkpoint
writes and reads that record as data and knows nothing of the trainer. A new field is resumed
because it is here, not because a save and a load both remembered its name (a test enumerates
the fields against what a resume restores).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

STATE_FORMAT = 2


@dataclass
class TrainerState:
    """A run's progress between two steps of Algorithm 1."""

    t: int = 0
    """Environment steps taken."""
    episode: int = 0
    """Index of the running training episode (its reset seed is a function of it)."""
    episode_actions: list[np.ndarray] = field(default_factory=list)
    """The running episode's actions so far: a resume replays them to rebuild the environment's state."""
    ep_ret: float = 0.0
    """The running episode's return so far."""
    ep_len: int = 0
    """The running episode's length so far."""
    obs: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """The observation the next action is taken on (checked against the replay on resume)."""
    rows: list[dict[str, Any]] = field(default_factory=list)
    """Every finished epoch's metrics row."""
    sums: dict[str, Any] = field(default_factory=dict)
    """Running sums of the current epoch's update statistics."""
    n_updates: int = 0
    """Updates of the current epoch."""
    train_returns: list[float] = field(default_factory=list)
    """Returns of the current epoch's finished training episodes."""
    best_return: float = -math.inf
    """The best selected-agent test return among models with updates (what model_best.pt holds)."""
    elapsed: float = 0.0
    """Seconds of training so far, over every process that trained the run."""
    rng: dict[str, Any] | None = None
    """Every random stream (process and trainer) when the state was taken."""

    def to_dict(self, act_dim: int) -> dict[str, Any]:
        """The record a checkpoint stores (plain containers, floats for the sums)."""
        out: dict[str, Any] = {"format": STATE_FORMAT}
        for f in fields(self):
            out[f.name] = getattr(self, f.name)
        out["episode_actions"] = np.array(self.episode_actions, dtype=np.float32).reshape(-1, act_dim)
        out["obs"] = np.asarray(self.obs)
        out["sums"] = {k: float(v) for k, v in self.sums.items()}
        return out

    @classmethod
    def from_dict(cls, record: dict[str, Any]) -> TrainerState:
        """The state of a checkpoint's record (format 1, from before this class, had the same content with
        ``epoch_sums``, ``epoch_updates`` and ``epoch_train_returns``)."""
        renamed = {"epoch_sums": "sums", "epoch_updates": "n_updates", "epoch_train_returns": "train_returns"}
        values = {renamed.get(k, k): v for k, v in record.items() if k != "format"}
        state = cls(**{f.name: values[f.name] for f in fields(cls) if f.name in values})
        state.episode_actions = list(state.episode_actions)
        state.sums, state.train_returns = dict(state.sums), list(state.train_returns)
        return state
