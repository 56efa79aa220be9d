"""Simulate an exported NIR graph with Rockpool (a third consumer from NIR's support list); compare with the model.

Rockpool is not a dependency of qcsane: ``.venv/bin/pip install rockpool`` (3.1.0 installs here with
no other change), then ``.venv/bin/python experiments/nir_rockpool.py RUN_OR_MODEL actor.nir``.
Rockpool's importer (``rockpool.nn.modules.from_nir``) reads a CubaLIF as its ``LIFTorch``: it derives
its step from the node (``dt = min(tau_mem / (1 + r))``), not from the graph's ``dt`` metadata, and
decays exactly (``exp(-dt / tau)``) where the file's metadata say forward Euler. Prints one JSON
object: the agreement of its actions with the model's over observations of real episodes.
"""

from __future__ import annotations

import json
import sys

import nir
import numpy as np
import torch
from rockpool.nn.modules import from_nir

from qcsane.deploy.energy import record_observations
from qcsane.model import Model
from qcsane.studies.robustness import resolve_model


def main(target: str, graph_file: str, episodes: int = 2) -> dict:
    graph = nir.read(graph_file)
    meta = graph.metadata
    model = Model.load(resolve_model(target)[0], device="cpu")
    agent = int(meta["agent"])
    policy = model.actor.numpy_policy(agent)
    obs, _ = record_observations(model, model.env_id, agent, episodes, 0)
    spikes = policy.spike_trains(obs)[0]  # the host's encoder: [obs_dim * pop, T, B]
    net = from_nir(graph)
    steps = int(meta["spike_ts"])
    with torch.no_grad():  # Rockpool runs [batch, time, channels]; a fresh state per call: every action from rest
        out = net(torch.from_numpy(np.ascontiguousarray(spikes.transpose(2, 1, 0))).float())
        out = out[0] if isinstance(out, tuple) else out
    mu = out.numpy().reshape(obs.shape[0], steps, -1).sum(1)
    actions = policy.act_limit * np.tanh(mu)
    err = np.abs(actions - policy.act(obs)).max(-1)
    return {
        "consumer": "rockpool.nn.modules.from_nir (rockpool 3.1.0)",
        "observations": int(obs.shape[0]),
        "agent": agent,
        "max_abs_action_error": float(err.max()),
        "actions_within_1e-5": float((err <= 1e-5).mean()),
    }


if __name__ == "__main__":
    print(json.dumps(main(*sys.argv[1:3])))
