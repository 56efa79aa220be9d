"""Every random stream a training run draws from, as one record: a checkpoint holds it, resume and a
second ``run()`` restore it, so what the process does between two runs is not the run's.

The run's streams are its own generators (the trainer's sampling one, the action space's) and torch's,
which the networks draw from. Python's ``random`` and NumPy's global state belong to the process: a run
seeds and records them only when its user asks (``seed_globals``, for an environment that draws from them).
"""

from __future__ import annotations

import random
from typing import Any

import gymnasium as gym
import numpy as np
import torch


def seed_globals(seed: int) -> None:
    """Seed Python's ``random`` and NumPy's global stream (what ``seed_globals=True`` asks for)."""
    np.random.seed(seed)
    random.seed(seed)


def capture(sample_rng: np.random.Generator, action_space: gym.Space, globals_: bool = False) -> dict[str, Any]:
    """torch's streams (CPU, CUDA), the trainer's sampling one and the action space's; with ``globals_`` also
    NumPy's and Python's global ones."""
    streams: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        "sample": sample_rng.bit_generator.state,
        "action_space": action_space.np_random.bit_generator.state,
    }
    if globals_:
        streams.update(numpy=np.random.get_state(), python=random.getstate())
    return streams


def restore(rng: dict[str, Any], sample_rng: np.random.Generator, action_space: gym.Space) -> None:
    """Set every stream :func:`capture` recorded back to where it was (the global ones only if it recorded them)."""
    torch.set_rng_state(rng["torch"])
    if rng["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    if rng.get("numpy") is not None:
        np.random.set_state(rng["numpy"])
    if rng.get("python") is not None:
        random.setstate(rng["python"])
    sample_rng.bit_generator.state = rng["sample"]
    action_space.np_random.bit_generator.state = rng["action_space"]
