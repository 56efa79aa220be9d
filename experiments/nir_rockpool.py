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

import numpy as np
import torch
from nir_consumer import agreement, consumer_inputs
from rockpool.nn.modules import from_nir


def main(target: str, graph_file: str, episodes: int = 2) -> dict:
    x = consumer_inputs(target, graph_file, episodes)
    net = from_nir(x["graph"])
    steps, spikes = int(x["meta"]["spike_ts"]), x["spikes"]
    with torch.no_grad():  # Rockpool runs [batch, time, channels]; a fresh state per call: every action from rest
        out = net(torch.from_numpy(np.ascontiguousarray(spikes.transpose(2, 1, 0))).float())
        out = out[0] if isinstance(out, tuple) else out
    mu = out.numpy().reshape(x["obs"].shape[0], steps, -1).sum(1)
    return {
        "consumer": "rockpool.nn.modules.from_nir (rockpool 3.1.0)",
        "observations": int(x["obs"].shape[0]),
        "agent": x["agent"],
        **agreement(x["policy"], mu, x["want"]),
    }


if __name__ == "__main__":
    print(json.dumps(main(*sys.argv[1:3])))
