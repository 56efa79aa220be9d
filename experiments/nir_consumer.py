"""What a check of a NIR consumer starts from: the graph, the model it was exported from, and the encoder's
spike trains of observations of real episodes (the host part), with the model's own actions to compare."""

from __future__ import annotations

from typing import Any

import nir
import numpy as np

from qcsane.deploy.energy import record_observations
from qcsane.model import Model
from qcsane.rundir.zoo import resolve_model


def consumer_inputs(target: str, graph_file: str, episodes: int) -> dict[str, Any]:
    """graph, meta, model, agent, policy, obs (normalised), spikes [obs_dim * pop, T, B] and the model's actions."""
    graph = nir.read(graph_file)
    meta = graph.metadata
    model = Model.load(resolve_model(target)[0], device="cpu")
    agent = int(meta["agent"])
    policy = model.actor.numpy_policy(agent)
    obs, _ = record_observations(model, model.env_id, agent, episodes, 0)
    spikes = policy.spike_trains(obs)[0]
    return {
        "graph": graph,
        "meta": meta,
        "model": model,
        "agent": agent,
        "policy": policy,
        "obs": obs,
        "spikes": spikes,
        "want": policy.act(obs),
    }


def agreement(policy: Any, mu: np.ndarray, want: np.ndarray) -> dict[str, float]:
    """The consumer's actions (from its summed outputs ``mu``) against the model's."""
    err = np.abs(policy.act_limit * np.tanh(mu) - want).max(-1)
    return {"max_abs_action_error": float(err.max()), "actions_within_1e-5": float((err <= 1e-5).mean())}
