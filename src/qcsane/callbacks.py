"""What ``learn(callback=...)`` accepts: a function of each epoch's metrics row, or Stable-Baselines3 callbacks.

An SB3 ``BaseCallback`` (anything with ``init_callback`` and ``on_step``), or a list of them, is driven
as SB3's SAC drives it (``train_freq=1``): ``init_callback(agent)`` and ``on_training_start`` once per
``learn``, then each environment step ``on_rollout_start``, ``update_locals`` (``actions``, ``rewards``,
``new_obs``, ``dones``, ``infos``, batches of one environment), ``on_step`` and ``on_rollout_end``,
and ``on_training_end`` last. ``on_step`` returning False stops training after that step. SB3 itself
is needed only for a list (its ``CallbackList``); ``self.logger`` (SB3's logger) is not provided:
qcsane's record of a run is its run directory.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

RowCallback = Callable[[dict[str, Any]], Any]
StepCallback = Callable[[dict[str, Any]], Any]


def is_sb3_callback(callback: Any) -> bool:
    """Whether ``callback`` has SB3's ``BaseCallback`` surface (a list of such callbacks counts)."""
    if isinstance(callback, (list, tuple)):
        return bool(callback) and all(is_sb3_callback(c) for c in callback)
    return hasattr(callback, "init_callback") and hasattr(callback, "on_step")


@contextmanager
def sb3_callback(
    callback: Any, agent: Any, total_timesteps: int
) -> Iterator[tuple[RowCallback | None, StepCallback | None]]:
    """``(row_callback, on_step)`` for :meth:`Trainer.run` from what ``learn`` was given; an SB3 callback is
    started on entry and ended on exit (also when training raises, as SB3's ``learn`` does not: the
    callback's files are closed either way)."""
    if callback is None:
        yield None, None
        return
    if not is_sb3_callback(callback):
        if not callable(callback):
            raise TypeError(
                f"learn(callback=...) takes a function of each epoch's metrics row or SB3 BaseCallbacks, "
                f"got {type(callback).__name__}"
            )
        yield callback, None
        return
    if isinstance(callback, (list, tuple)):
        from stable_baselines3.common.callbacks import CallbackList

        callback = CallbackList(list(callback))
    callback.init_callback(agent)
    callback.on_training_start({"total_timesteps": total_timesteps, "callback": callback}, {})

    def on_step(step_locals: dict[str, Any]) -> bool:
        callback.on_rollout_start()
        callback.update_locals(step_locals)
        go_on = bool(callback.on_step())
        callback.on_rollout_end()
        return go_on

    try:
        yield None, on_step
    finally:
        callback.on_training_end()


def step_locals(action: Any, reward: float, next_obs: Any, terminated: bool, truncated: bool) -> dict[str, Any]:
    """One step as Stable-Baselines3's callbacks see it (``self.locals``): batches of one environment."""
    done = bool(terminated or truncated)
    infos = [{"TimeLimit.truncated": bool(truncated and not terminated)}]
    return {
        "actions": np.asarray(action)[None],
        "rewards": np.array([reward], dtype=np.float32),
        "new_obs": np.asarray(next_obs)[None],
        "dones": np.array([done]),
        "infos": infos,
    }
