"""NIR export of the spiking actor: the graph states its conventions, its host part is exported beside it.

The graph (input: the encoder's spike trains; output: the decoder's contribution of one
time step) holds per spiking layer an ``Affine`` (weight, bias) into a ``CubaLIF``, then
the population decoder as an ``Affine`` (block-diagonal: each action reads its own
population, weights and bias divided by ``spike_ts``, so the outputs of one action's
``spike_ts`` steps sum to the decoder's mean). The neuron,

    c_t = 0.5 c_{t-1} + (W x_t + b);   v_t = 0.75 v_{t-1} (1 - s_{t-1}) + c_t;   s_t = [v_t > 0.5]

is NIR's current-based LIF (tau_syn dI/dt = -I + w_in S, tau_mem dv/dt = v_leak - v + r I,
spike when v > v_threshold, then v = v_reset) discretised by forward Euler at step ``dt``
with the current updated before the voltage within a step:

    tau_syn = dt / (1 - 0.5) = 2 dt,  w_in = tau_syn / dt = 2   (so I_t = 0.5 I_{t-1} + input_t)
    tau_mem = dt / (1 - 0.75) = 4 dt, r = tau_mem / dt = 4      (so v_t = 0.75 v_{t-1} + I_t)
    v_leak = 0, v_threshold = 0.5, v_reset = 0                   (reset by multiplication with 1 - s = to zero)

Those conventions are in the file (:func:`graph_metadata`): ``dt`` (1e-4; at 1e-3 the decay
factors of a simulator that derives them from the taus turn negative), the update order,
``spike_ts`` steps per action with every state reset before each action, a spike of
amplitude 1 lasting one step, and the input and output layouts.

What NIR has no node for stays on the host and is written beside the graph as plain JSON
(:func:`host_part`): the observation normaliser, the Gaussian receptive fields (exp of a
squared distance), the regular-spike encoder (an integrate-and-fire neuron with a
*subtractive* reset by 0.999, where NIR's reset sets v to v_reset), the sum over steps, the
action limit with tanh and the map onto the environment's action box. docs/deploy.md holds
a host loop of a few dozen NumPy lines that runs both files (tested).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from qcsane.deploy.facts import INVALID_INPUT, deployment_facts
from qcsane.errors import StudyError
from qcsane.fast.numpy_policy import SpikingArrays
from qcsane.files import atomic_write_json
from qcsane.model import Model
from qcsane.neurons import Neuron, NeuronConstants

DT = 1e-4
"""The Euler step the exported time constants are written for (snnTorch's NIR import assumes it)."""


def _spiking_arrays(model: Model, member: int) -> SpikingArrays:
    if model.config.actor != "spiking":
        raise StudyError("NIR export needs a spiking actor (this model's actor is an MLP)")
    params = model.actor.numpy_policy(model.agent(member)).params
    assert isinstance(params, SpikingArrays)
    neuron = params.neurons
    if not _is_lif(neuron) and neuron.nir_node(1, DT) is None:
        raise StudyError(
            f"NIR export: the neuron model {neuron.name!r} has no NIR node (its nir_node returns None; NIR's "
            "neurons are LIF, CubaLIF, IF, LI and I); export ONNX instead (qcsane export --format onnx)"
        )
    return params


def _is_lif(neuron: Neuron) -> bool:
    """The published LIF, whose conventions the graph's metadata spells out."""
    return isinstance(neuron, NeuronConstants) and neuron.fast


def host_path(path: str | Path) -> Path:
    """The host part's file beside a graph: ``actor.nir`` -> ``actor.host.json``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.host.json")


def graph_metadata(model: Model, member: int) -> dict[str, Any]:
    """The conventions a simulator needs to reproduce the graph, as the graph's metadata."""
    from qcsane.version import __version__

    c, s = model.config, model.spec
    neurons = _spiking_arrays(model, member).neurons
    if not isinstance(neurons, NeuronConstants) or not _is_lif(neurons):  # a model with a NIR node of its own
        return {
            "producer": f"qcsane {__version__}",
            "env_id": s.env_id,
            "agent": member,
            **deployment_facts(model),
            "dt": DT,
            "neuron": json.dumps(neurons.describe()),
            "spike_ts": c.spike_ts,
        }
    return {
        "producer": f"qcsane {__version__}",
        "env_id": s.env_id,
        "agent": member,
        "steps_trained": "unknown" if model.steps_trained is None else model.steps_trained,
        "gradient_updates": "unknown" if model.updates is None else model.updates,
        **deployment_facts(model),
        "dt": DT,
        "integration": "forward Euler at dt (not exact exponential decay): I += dt / tau_syn * (-I + w_in * x); "
        "v += dt / tau_mem * (v_leak - v + r * I), with the I of this step; spike when v > v_threshold, then "
        "v = v_reset. With the node's constants this is exactly the neuron below.",
        "neuron": "current-based LIF: c_t = current_decay * c_{t-1} + x_t; v_t = voltage_decay * v_{t-1} * "
        "(1 - s_{t-1}) + c_t; s_t = [v_t > threshold]",
        "current_decay": float(neurons.current_decay),
        "voltage_decay": float(neurons.voltage_decay),
        "threshold": float(neurons.threshold),
        "v_reset": 0.0,
        "spike_ts": c.spike_ts,
        "reset_per_action": "every state (current, voltage, spike) is zero before each action's spike_ts steps",
        "update_order": "within a step: current first, then voltage from the new current, then the spike",
        "reset": "after a spike the voltage is v_reset = 0 (the published v_t = 0.75 v_{t-1} (1 - s_{t-1}) + c_t)",
        "spike_amplitude": 1.0,
        "spike_duration_steps": 1,
        "input_layout": f"encoder spikes of one step, [obs_dim * encoder_pop] = [{s.obs_dim} * {c.encoder_pop_dim}], "
        "index o * encoder_pop + k (observation o, receptive field k)",
        "output_layout": f"the decoder's contribution of one step, [act_dim] = [{s.act_dim}]; the sum over the "
        "action's spike_ts steps is the mean action before tanh",
        "host_part": "receptive fields, encoder, sum over steps, tanh: the .host.json file beside this one",
    }


def host_part(model: Model, member: int) -> dict[str, Any]:
    """What runs on the host, as plain data (lists of float64)."""
    p = _spiking_arrays(model, member)
    norm, s, c = model.normalizer, model.spec, p.neurons
    offset, scale = s.env_affine()

    def lst(a: Any) -> Any:
        return np.asarray(a, dtype=np.float64).tolist()

    return {
        "invalid_input": INVALID_INPUT,
        **{k: v for k, v in deployment_facts(model).items() if k != "invalid_input"},
        "normalizer": {
            "mean": lst(norm.mean),
            "var": lst(norm.var),
            "eps": norm.eps,
            "clip": norm.clip,
            "formula": "z = clip((obs - mean) / sqrt(var + eps), -clip, clip)",
        },
        "receptive_fields": {
            "mean": lst(p.encoder_mean),
            "std": lst(p.encoder_std),
            "formula": "a[o, k] = exp(-(z[o] - mean[o, k])^2 / (2 std[o, k]^2)), flattened o-major",
        },
        "encoder": {
            "threshold": c.encoder_threshold,
            "formula": "v += a; s = v > threshold; v -= threshold * s (subtractive reset), every step from v = 0",
        },
        "spike_ts": p.spike_ts,
        "action": {
            "limit": lst(model.actor.numpy_policy(member).act_limit * np.ones(s.act_dim)),
            "env_offset": lst(offset),
            "env_scale": lst(scale),
            "low": lst(s.act_low),
            "high": lst(s.act_high),
            "formula": "mu = sum of the graph's outputs over the spike_ts steps; "
            "action = clip(env_offset + env_scale * limit * tanh(mu), low, high)",
        },
    }


BIASES = ("affine", "neuron")
"""Where a layer's bias goes: the ``Affine`` node's bias (the default), or weights from always-on neurons."""


def build_graph(model: Model, member: int | None = None, bias: str = "affine") -> Any:
    """The NIR graph of agent ``member``'s spiking layers and decoder (default: the selected agent).

    ``bias="neuron"``: every ``Affine`` bias is zero (what importers such as NIR's Lava example
    require) and each bias is a weight column from *always-on* units instead: the graph's input
    ends in ``bias_inputs`` entries the host sets to 1 every step, and each spiking layer ends in
    neurons that fire every step (their input current exceeds the threshold from the first step),
    feeding the next layer's bias. Exact, as a spike is 1. In a quantised model every added weight
    stays within the layer's largest weight (on its grid): a bias beyond it is split over several
    columns, and enough always-on units drive the next ones.
    """
    import nir

    member = model.selected if member is None else member
    p = _spiking_arrays(model, member)
    c = p.neurons
    act_dim, pop = p.decoder_weight.shape
    blocks = np.zeros((act_dim, act_dim * pop))
    for a in range(act_dim):  # action a reads neurons a * pop .. (a + 1) * pop - 1
        blocks[a, a * pop : (a + 1) * pop] = p.decoder_weight[a] / p.spike_ts
    layers = [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in p.snn]
    layers.append((blocks, np.asarray(p.decoder_bias, np.float64) / p.spike_ts))
    if bias == "neuron":
        layers, bias_inputs = _bias_neurons(layers, c, model.quantization is not None)
    elif bias == "affine":
        bias_inputs = 0
    else:
        raise StudyError(f"bias must be one of {', '.join(BIASES)}, got {bias!r}")
    nodes: dict[str, Any] = {"input": nir.Input(input_type=np.array([layers[0][0].shape[1]]))}
    edges, previous = [], "input"
    names = [f"hidden{i}" for i in range(len(p.snn) - 1)] + ["out"]
    for name, (w, b) in zip(names, layers):
        nodes[f"{name}.synapse"] = nir.Affine(weight=w.astype(np.float32), bias=b.astype(np.float32))
        nodes[f"{name}.lif"] = c.nir_node(w.shape[0], DT)
        edges += [(previous, f"{name}.synapse"), (f"{name}.synapse", f"{name}.lif")]
        previous = f"{name}.lif"
    w, b = layers[-1]
    nodes["decoder"] = nir.Affine(
        weight=w.astype(np.float32),
        bias=b.astype(np.float32),
        metadata={"role": "population decoder, per step: its outputs summed over spike_ts steps give mu"},
    )
    edges += [(previous, "decoder"), ("decoder", "output")]
    nodes["output"] = nir.Output(output_type=np.array([act_dim]))
    meta = graph_metadata(model, member)
    if bias == "neuron":
        meta.update(
            bias="neuron: every Affine bias is zero; the input's last bias_inputs entries are 1 at every step and "
            "each spiking layer's last neurons fire at every step, their weights into the next layer being its bias",
            bias_inputs=bias_inputs,
        )
    return nir.NIRGraph(nodes=nodes, edges=edges, metadata=meta)


Arrays = list[tuple[np.ndarray, np.ndarray]]


def _bias_neurons(layers: Arrays, neuron: Neuron, quantized: bool) -> tuple[Arrays, int]:
    """``layers`` (spiking ones, then the decoder) rewritten with zero biases; and the count of bias inputs."""
    if not _is_lif(neuron):
        raise StudyError("bias neurons are built for the published LIF (they must fire at every step)")
    assert isinstance(neuron, NeuronConstants)
    limits = [float(np.abs(w).max()) if quantized else np.inf for w, _ in layers]
    columns = [_split(b, limit) for (_, b), limit in zip(layers, limits)]
    # always-on units into each layer: enough for its bias columns and, but for the decoder's, to drive
    # the always-on neurons it feeds forward (their current from the first step above the threshold)
    drive = [1.0 if np.isinf(limit) else limit for limit in limits]
    ones = [max(cols.shape[1], _above(neuron.threshold, d)) for cols, d in zip(columns[:-1], drive)]
    ones.append(columns[-1].shape[1])
    out: Arrays = []
    for i, ((w, _), cols) in enumerate(zip(layers, columns)):
        n_out, n_in = w.shape
        later = ones[i + 1] if i + 1 < len(layers) else 0  # always-on neurons this layer adds
        full = np.zeros((n_out + later, n_in + ones[i]))
        full[:n_out, :n_in] = w
        full[:n_out, n_in : n_in + cols.shape[1]] = cols
        full[n_out:, n_in:] = drive[i]
        out.append((full, np.zeros(n_out + later)))
    return out, ones[0]


def _above(threshold: float, weight: float) -> int:
    """The fewest inputs of ``weight`` whose sum is clearly above ``threshold`` (in float32 too)."""
    count = int(threshold / weight) + 1
    while count * weight <= threshold * (1 + 1e-5):
        count += 1
    return count


def _split(b: np.ndarray, limit: float) -> np.ndarray:
    """``b`` as columns whose entries stay within ``limit`` (one column when there is no limit)."""
    if np.isinf(limit):
        return b[:, None]
    count = max(1, int(np.ceil(np.abs(b).max() / limit - 1e-9)))  # the 1e-9: a bias at the limit is one column
    parts, rest = [], b.copy()
    for _ in range(count):
        parts.append(np.clip(rest, -limit, limit))
        rest = rest - parts[-1]
    return np.stack(parts, 1)


def export_nir(model: Model, path: str | Path, member: int | None = None, bias: str = "affine") -> Path:
    """Write agent ``member``'s graph as a NIR file (HDF5) and its host part beside it (``<stem>.host.json``)."""
    import nir

    member = model.selected if member is None else member
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    graph = build_graph(model, member, bias)
    host = host_part(model, member) | {"bias_inputs": int(graph.metadata.get("bias_inputs", 0))}
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        nir.write(str(tmp), graph)
        atomic_write_json(host_path(path), host)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def verify_nir(model: Model, path: str | Path, observations: np.ndarray, member: int | None = None) -> dict[str, Any]:
    """Read the file back with ``nir``, simulate it with snnTorch's NIR import, compare with the model.

    ``observations`` are normalised observations; the host computes the encoder's spikes and,
    from the sum of the consumer's outputs over the steps, the deterministic actions (the
    policy's units, as the model's NumPy policy gives them).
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
    trains = policy.spike_trains(obs)  # the model's own spikes: encoder first
    graph = nir.read(str(path))
    with contextlib.redirect_stdout(io.StringIO()):  # the importer prints its graph rewrites
        net = import_from_nir(graph)
    for module in net.modules():
        if hasattr(module, "reset_mem"):
            module.reset_mem()  # every observation is one action: spike_ts steps from rest
    mu = np.zeros((obs.shape[0], p.decoder_weight.shape[0]))
    ones = np.ones((obs.shape[0], int(graph.metadata.get("bias_inputs", 0))), dtype=np.float32)
    with torch.no_grad():
        for t in range(int(graph.metadata.get("spike_ts", p.spike_ts))):
            step = np.concatenate([trains[0][:, t].T, ones], axis=1)
            result = net(torch.from_numpy(np.ascontiguousarray(step)))[0]
            mu += (result[0] if isinstance(result, tuple) else result).numpy()
    actions = policy.act_limit * np.tanh(mu)
    want = policy.act(obs)
    return {
        "consumer": f"snnTorch {snntorch.__version__} (snntorch.import_nir), nir {metadata.version('nir')}",
        "observations": int(obs.shape[0]),
        "actions_within_1e-5": float((np.abs(actions - want).max(-1) <= 1e-5).mean()),
        "max_abs_action_error": float(np.abs(actions - want).max()),
        "dt": DT,
    }
