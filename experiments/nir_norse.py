"""Simulate an exported NIR graph with Norse, told only what the file says; compare with the model's actions.

Norse is not a dependency of qcsane (its 1.1.0 release is a source distribution that builds
against the installed torch): ``pip install --no-deps --no-build-isolation --target /tmp/norse norse``
then ``PYTHONPATH=/tmp/norse .venv/bin/python experiments/nir_norse.py RUN_OR_MODEL actor.nir``.
Prints one JSON object: output agreement and action error over observations of real episodes.
"""

from __future__ import annotations

import json
import sys

import nir
import numpy as np
import torch
from norse.torch import from_nir

from qcsane.deploy.energy import record_observations
from qcsane.model import Model
from qcsane.studies.robustness import resolve_model


def main(target: str, graph_file: str, episodes: int = 5) -> dict:
    graph = nir.read(graph_file)
    meta = graph.metadata
    model = Model.load(resolve_model(target)[0], device="cpu")
    agent = int(meta["agent"])
    policy = model.actor.numpy_policy(agent)
    obs, _ = record_observations(model, model.env_id, agent, episodes, 0)
    spikes = policy.spike_trains(obs)[0]  # the host's encoder: [obs_dim * pop, T, B]
    result = {}
    for dt in (float(meta["dt"]), 1e-3):  # what the file says, and Norse's default
        net = from_nir(graph, dt=dt, ignore_warnings=True)
        state, mu = None, np.zeros((obs.shape[0], model.spec.act_dim))
        with torch.no_grad():
            for t in range(int(meta["spike_ts"])):  # every action from rest: a fresh state
                out, state = net(torch.from_numpy(np.ascontiguousarray(spikes[:, t].T)).float(), state)
                mu += out.numpy()
        actions = policy.act_limit * np.tanh(mu)
        err = np.abs(actions - policy.act(obs)).max(-1)
        result[f"dt={dt:g}"] = {
            "max_abs_action_error": float(err.max()),
            "actions_within_1e-5": float((err <= 1e-5).mean()),
        }
    return {"consumer": "norse.torch.from_nir", "observations": int(obs.shape[0]), "agent": agent, **result}


if __name__ == "__main__":
    print(json.dumps(main(*sys.argv[1:3])))
