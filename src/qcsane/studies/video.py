"""Video of the selected agent: MuJoCo offscreen rendering written with imageio/ffmpeg.

On a machine without a display set ``MUJOCO_GL=egl`` (GPU or Mesa EGL); ``osmesa``
needs Mesa's OSMesa library. This module sets ``egl`` when no choice was made.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def record_video(model, env_id: str, path: str | Path, seed: int = 0, fps: int | None = None) -> float:
    """Play one deterministic episode of the selected agent and write it to ``path``; returns its return."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import imageio.v2 as imageio

    from qcsane.envs import make_env

    # predict answers in the env's own units: the env is not rescaled here
    env = make_env(env_id, max_episode_steps=model.config.max_ep_len, rescale=False, render_mode="rgb_array")
    rate = fps or int(env.metadata.get("render_fps", 30))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    total = 0.0
    try:
        with imageio.get_writer(tmp, fps=rate, macro_block_size=1) as writer:
            obs, _ = env.reset(seed=seed)
            writer.append_data(np.asarray(env.render()))  # type: ignore[attr-defined]
            while True:
                action, _ = model.predict(obs, deterministic=True)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                writer.append_data(np.asarray(env.render()))  # type: ignore[attr-defined]
                if terminated or truncated:
                    break
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
        env.close()
    return total
