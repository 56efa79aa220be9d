"""Every random stream a training run draws from, as one record: a checkpoint holds it, resume and a
second ``run()`` restore it, so what the process does between two runs is not the run's."""

from __future__ import annotations

import random
from typing import Any

import gymnasium as gym
import numpy as np
import torch


def capture(sample_rng: np.random.Generator, action_space: gym.Space) -> dict[str, Any]:
    """The process's streams (torch, CUDA, NumPy, Python), the trainer's sampling one and the action space's."""
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "sample": sample_rng.bit_generator.state,
        "action_space": action_space.np_random.bit_generator.state,
    }


def restore(rng: dict[str, Any], sample_rng: np.random.Generator, action_space: gym.Space) -> None:
    """Set every stream :func:`capture` recorded back to where it was."""
    torch.set_rng_state(rng["torch"])
    if rng["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    sample_rng.bit_generator.state = rng["sample"]
    action_space.np_random.bit_generator.state = rng["action_space"]
