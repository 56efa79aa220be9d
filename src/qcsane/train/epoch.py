"""The test round at an epoch's end (Algorithm 1): every agent tested, the winner followed, the epoch's row.

Its row is what metrics.csv records: the step, each agent's mean test return, the selected agent's
(the published metric) and its held-out return, the epoch's training returns, the update statistics
averaged over the epoch's updates, alpha and the diagnostics (:mod:`qcsane.train.diagnostics`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from qcsane.buffer import ReplayBuffer
from qcsane.envs import EnvSource
from qcsane.evaluation import epoch_test_episodes, heldout_test_episodes, run_episodes
from qcsane.model import Model
from qcsane.train import diagnostics
from qcsane.train.state import TrainerState


def run_test_round(
    model: Model, source: EnvSource, test_envs: list[Any], buffer: ReplayBuffer, state: TrainerState, fps: float
) -> dict[str, Any]:
    """Test every agent, select the winner (``model.select``) and return the epoch's row; the epoch's sums,
    update count and training returns in ``state`` start again from zero."""
    c = model.config
    sums, n_updates, train_returns = state.sums, state.n_updates, state.train_returns
    state.sums, state.n_updates, state.train_returns = {}, 0, []
    index = (state.t - 1) // c.steps_per_epoch
    episodes = epoch_test_episodes(c.n_agents, c.num_test_episodes, c.seed, index)
    returns, _ = run_episodes(model, source, episodes, c.max_ep_len, envs=test_envs)
    per_agent = returns.reshape(c.n_agents, c.num_test_episodes).mean(1)
    selected = model.select(per_agent)
    # The published metric is the best of n means on the episodes that chose it (optimistic);
    # the held-out return is the chosen agent's on reset seeds no agent was selected on.
    trajectories = diagnostics.Trajectories()
    heldout = heldout_test_episodes(selected, c.num_test_episodes, c.seed, index)
    heldout_returns, _ = run_episodes(
        model, source, heldout, c.max_ep_len, envs=test_envs, observer=trajectories.observe
    )
    row: dict[str, Any] = {
        "step": state.t,
        "epoch": index,
        "time_s": round(state.elapsed, 3),
        "fps": round(fps, 2),
    }
    for i, r in enumerate(per_agent):
        row[f"eval_return_agent{i}"] = float(r)
    row["eval_return_selected"] = float(per_agent[selected])
    row["eval_return_heldout"] = float(heldout_returns.mean())
    row["selected_agent"] = selected
    row["train_episode_return"] = float(np.mean(train_returns)) if train_returns else float("nan")
    row["updates"] = n_updates
    for k, v in sums.items():
        row[k] = float(v) / max(n_updates, 1)
    row["alpha"] = model.alpha
    row.update(diagnostics.epoch_diagnostics(model, buffer, trajectories, index))
    return row
