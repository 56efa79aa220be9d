"""NIR export of the spiking mean path, and its verification by an independent consumer (snnTorch).

What the graph holds (input: the encoder's spike trains; output: the output population's
spikes), per spiking layer an ``Affine`` (weight, bias) into a ``CubaLIF``. The neuron here,

    c_t = 0.5 c_{t-1} + (W x_t + b);   v_t = 0.75 v_{t-1} (1 - s_{t-1}) + c_t;   s_t = [v_t > 0.5]

is NIR's current-based LIF (tau_syn dI/dt = -I + w_in S, tau_mem dv/dt = v_leak - v + r I,
spike when v > v_threshold, then v = v_reset) discretised by forward Euler at step ``dt``
(snnTorch's import uses dt = 1e-4) with

    tau_syn = dt / (1 - 0.5) = 2 dt,  w_in = tau_syn / dt = 2   (so I_t = 0.5 I_{t-1} + input_t)
    tau_mem = dt / (1 - 0.75) = 4 dt, r = tau_mem / dt = 4      (so v_t = 0.75 v_{t-1} + I_t)
    v_leak = 0, v_threshold = 0.5, v_reset = 0                   (reset by multiplication with 1 - s = to zero)

What stays on the host, because NIR has no node for it: the Gaussian receptive fields
(exp of a squared distance), the regular-spike encoder (an integrate-and-fire neuron with a
*subtractive* reset by 0.999, where NIR's reset sets v to v_reset), and the decoder (the
output population's firing rate over ``spike_ts`` steps, a weighted sum per action, tanh).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from qcsane.errors import StudyError
from qcsane.fast.numpy_policy import SpikingArrays
from qcsane.model import Model

DT = 1e-4
"""The Euler step the exported time constants are written for (snnTorch's NIR import assumes it)."""


def _spiking_arrays(model: Model, member: int) -> SpikingArrays:
    if model.config.actor != "spiking":
        raise StudyError("NIR export needs a spiking actor (this model's actor is an MLP)")
    if not 0 <= member < model.config.n_agents:
        raise StudyError(f"--agent must be in 0..{model.config.n_agents - 1}, got {member}")
    params = model.actor.numpy_policy(member).params
    assert isinstance(params, SpikingArrays)
    return params


def build_graph(model: Model, member: int | None = None) -> Any:
    """The NIR graph of agent ``member``'s spiking layers (default: the selected agent)."""
    import nir

    member = model.selected if member is None else member
    p = _spiking_arrays(model, member)
    c = p.neurons
    syn_keep, mem_keep = c.current_decay, c.voltage_decay
    nodes: dict[str, Any] = {"input": nir.Input(input_type=np.array([p.snn[0][0].shape[1]]))}
    edges, previous = [], "input"
    names = [f"hidden{i}" for i in range(len(p.snn) - 1)] + ["out"]
    for name, (w, b) in zip(names, p.snn):
        one = np.ones(w.shape[0], dtype=np.float32)
        tau_syn, tau_mem = DT / (1.0 - syn_keep), DT / (1.0 - mem_keep)
        nodes[f"{name}.synapse"] = nir.Affine(weight=np.array(w, dtype=np.float32), bias=np.array(b, np.float32))
        nodes[f"{name}.lif"] = nir.CubaLIF(
            tau_syn=tau_syn * one,
            tau_mem=tau_mem * one,
            r=(tau_mem / DT) * one,
            v_leak=0.0 * one,
            v_threshold=c.threshold * one,
            v_reset=0.0 * one,
            w_in=(tau_syn / DT) * one,
        )
        edges += [(previous, f"{name}.synapse"), (f"{name}.synapse", f"{name}.lif")]
        previous = f"{name}.lif"
    nodes["output"] = nir.Output(output_type=np.array([p.snn[-1][0].shape[0]]))
    edges.append((previous, "output"))
    return nir.NIRGraph(nodes=nodes, edges=edges)


def export_nir(model: Model, path: str | Path, member: int | None = None) -> Path:
    """Write agent ``member``'s spiking layers as a NIR file (HDF5)."""
    import nir

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    nir.write(str(tmp), build_graph(model, member))
    tmp.replace(path)
    return path


def verify_nir(model: Model, path: str | Path, observations: np.ndarray, member: int | None = None) -> dict[str, Any]:
    """Read the file back with ``nir``, simulate it with snnTorch's NIR import, compare with the model.

    ``observations`` are normalised observations; the host computes the encoder's spikes and,
    from the consumer's output spikes, the decoded deterministic actions.
    """
    import contextlib
    import io
    from importlib import metadata

    import nir
    import snntorch
    import torch
    from snntorch.import_nir import import_from_nir

    member = model.selected if member is None else member
    p = _spiking_arrays(model, member)
    policy = model.actor.numpy_policy(member)
    obs = np.asarray(observations, dtype=np.float32)
    trains = policy.spike_trains(obs)  # the model's own spikes: encoder first, output last
    with contextlib.redirect_stdout(io.StringIO()):  # the importer prints its graph rewrites
        net = import_from_nir(nir.read(str(path)))
    for module in net.modules():
        if hasattr(module, "reset_mem"):
            module.reset_mem()  # every observation is one action: spike_ts steps from rest
    out = []
    with torch.no_grad():
        for t in range(p.spike_ts):
            result = net(torch.from_numpy(np.ascontiguousarray(trains[0][:, t].T)))[0]
            spikes = result[0] if isinstance(result, tuple) else result
            out.append(spikes.numpy())
    consumer_spikes = np.ascontiguousarray(np.stack(out, 1).transpose(2, 1, 0))  # [N_out, T, B] like the model's
    model_spikes = trains[-1]
    actions = policy.decode(consumer_spikes, obs.shape[0])
    want = policy.act(obs)
    return {
        "consumer": f"snnTorch {snntorch.__version__} (snntorch.import_nir), nir {metadata.version('nir')}",
        "observations": int(obs.shape[0]),
        "output_spike_agreement": float((consumer_spikes == model_spikes).mean()),
        "actions_identical": float((np.abs(actions - want).max(-1) == 0).mean()),
        "max_abs_action_error": float(np.abs(actions - want).max()),
        "dt": DT,
    }
