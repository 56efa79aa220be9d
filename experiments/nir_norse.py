"""Simulate an exported NIR graph with Norse, told only what the file says; compare with the model's actions.

Norse is not a dependency of qcsane (its 1.1.0 release is a source distribution that builds
against the installed torch): ``pip install --no-deps --no-build-isolation --target /tmp/norse norse``
then ``PYTHONPATH=/tmp/norse .venv/bin/python experiments/nir_norse.py RUN_OR_MODEL actor.nir``.
Prints one JSON object: output agreement and action error over observations of real episodes.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import torch
from nir_consumer import agreement, consumer_inputs
from norse.torch import from_nir


def main(target: str, graph_file: str, episodes: int = 5) -> dict:
    x = consumer_inputs(target, graph_file, episodes)
    meta, spikes, result = x["meta"], x["spikes"], {}
    for dt in (float(meta["dt"]), 1e-3):  # what the file says, and Norse's default
        net = from_nir(x["graph"], dt=dt, ignore_warnings=True)
        state, mu = None, np.zeros((x["obs"].shape[0], x["model"].spec.act_dim))
        with torch.no_grad():
            for t in range(int(meta["spike_ts"])):  # every action from rest: a fresh state
                out, state = net(torch.from_numpy(np.ascontiguousarray(spikes[:, t].T)).float(), state)
                mu += out.numpy()
        result[f"dt={dt:g}"] = agreement(x["policy"], mu, x["want"])
    return {"consumer": "norse.torch.from_nir", "observations": int(x["obs"].shape[0]), "agent": x["agent"], **result}


if __name__ == "__main__":
    print(json.dumps(main(*sys.argv[1:3])))
