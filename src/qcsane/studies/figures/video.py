"""Video of an evaluated episode: its actions replayed in a MuJoCo offscreen renderer, written with imageio/ffmpeg.

The episode is the one ``qcsane evaluate`` reports: its actions are recorded while the
evaluation runs and replayed from the same reset seed in an environment made the same way
(MuJoCo is deterministic), so the video's return is the table's. Acting again instead would
take another code path (one observation at a time), whose rounding can send a chaotic
environment elsewhere.

On a machine without a display set ``MUJOCO_GL=egl`` (GPU or Mesa EGL); ``osmesa``
needs Mesa's OSMesa library. This module sets ``egl`` when no choice was made.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np


class ActionRecorder:
    """A :data:`qcsane.evaluation.StepObserver` that keeps the actions of one episode (its index in the batch)."""

    def __init__(self, episode: int) -> None:
        self.episode, self.total = episode, 0.0
        self.actions: list[np.ndarray] = []

    def __call__(self, j: int, z: np.ndarray, action: np.ndarray, reward: float, terminated: bool, truncated: bool):
        if j == self.episode:
            self.actions.append(np.array(action, copy=True))
            self.total += reward


def record_video(
    env_id: str, actions: Sequence[np.ndarray], path: str | Path, seed: int, max_ep_len: int, fps: int | None = None
) -> float:
    """Replay ``actions`` from reset seed ``seed`` and write every frame to ``path``; returns the replay's return."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import imageio.v2 as imageio

    from qcsane.envs import make_env

    env = make_env(env_id, max_episode_steps=max_ep_len, render_mode="rgb_array")  # as the test episodes' envs
    rate = fps or int(env.metadata.get("render_fps", 30))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    total = 0.0
    try:
        with imageio.get_writer(tmp, fps=rate, macro_block_size=1) as writer:
            env.reset(seed=seed)
            writer.append_data(np.asarray(env.render()))  # type: ignore[attr-defined]
            for action in actions:
                _, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                writer.append_data(np.asarray(env.render()))  # type: ignore[attr-defined]
                if terminated or truncated:
                    break
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
        env.close()
    return total
