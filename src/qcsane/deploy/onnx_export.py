"""ONNX export of the deterministic acting path: raw observation -> action, so a robot needs only onnxruntime.

The graph holds one agent (default: the selected one): the observation normaliser and its
clipping (in float64, as :meth:`qcsane.model.Model.predict` computes them), then the
network in float32 with the ``spike_ts`` steps unrolled: the receptive fields, the
regular-spike encoder and the LIF layers step by step (the definitions of
:mod:`qcsane.neurons`), the population decoder, ``act_limit * tanh`` and the map onto the
environment's own action box. Input ``obs`` [batch, obs_dim] float32, output ``action``
[batch, act_dim] float32: what ``predict(obs, deterministic=True)`` returns. An observation
with a NaN or an infinity gives an action of NaNs (``predict`` raises): a failed sensor
never becomes a plausible command.

One self-contained file: the weights are inside (no external-data sidecar), and the model's
metadata (``metadata_props``: qcsane version, env id, sizes, action bounds, agent, training
step, normaliser constants) travel with it.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import statistics
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from qcsane.buffer import z_score
from qcsane.deploy.facts import deployment_facts
from qcsane.fast.numpy_policy import SpikingArrays
from qcsane.files import atomic_write_bytes
from qcsane.model import Model
from qcsane.neurons import encoder_step, population_decode, receptive_fields

OPSET = 18


def _t(a: Any, dtype: torch.dtype = torch.float32) -> Tensor:
    return torch.as_tensor(np.array(a), dtype=dtype)


class ActingGraph(nn.Module):
    """One agent's deterministic action for raw observations, written as plain tensor operations."""

    norm_mean: Tensor
    norm_std: Tensor
    act_limit: Tensor
    rf_mean: Tensor
    rf_std: Tensor
    dec_w: Tensor
    dec_b: Tensor
    env_offset: Tensor
    env_scale: Tensor
    env_low: Tensor
    env_high: Tensor

    def __init__(self, model: Model, member: int) -> None:
        super().__init__()
        norm = model.normalizer
        self.register_buffer("norm_mean", _t(norm.mean, torch.float64))
        self.register_buffer("norm_std", _t(norm.scale, torch.float64))
        offset, scale = model.spec.env_affine()
        self.register_buffer("env_offset", _t(offset, torch.float64))
        self.register_buffer("env_scale", _t(scale, torch.float64))
        self.register_buffer("env_low", _t(model.spec.act_low, torch.float64))
        self.register_buffer("env_high", _t(model.spec.act_high, torch.float64))
        self.clip = float(norm.clip)
        policy = model.actor.numpy_policy(member)
        self.activation = model.config.activation
        limit = policy.act_limit
        self.register_buffer("act_limit", _t(limit))
        p = policy.params
        self.spiking = isinstance(p, SpikingArrays)
        if isinstance(p, SpikingArrays):
            self.neurons, self.spike_ts = p.neurons, p.spike_ts
            self.register_buffer("rf_mean", _t(p.encoder_mean))
            self.register_buffer("rf_std", _t(p.encoder_std))
            self.weights = nn.ParameterList([nn.Parameter(_t(w), requires_grad=False) for w, _ in p.snn])
            self.biases = nn.ParameterList([nn.Parameter(_t(b), requires_grad=False) for _, b in p.snn])
            self.register_buffer("dec_w", _t(p.decoder_weight))
            self.register_buffer("dec_b", _t(p.decoder_bias))
        else:
            layers = [*p.trunk, p.mu_head]
            self.weights = nn.ParameterList([nn.Parameter(_t(w), requires_grad=False) for w, _ in layers])
            self.biases = nn.ParameterList([nn.Parameter(_t(b), requires_grad=False) for _, b in layers])

    def forward(self, obs: Tensor) -> Tensor:
        finite = torch.isfinite(obs).all(-1, keepdim=True)
        x = torch.where(finite, obs, torch.zeros_like(obs)).to(torch.float64)  # the network never sees NaN
        z = z_score(x, self.norm_mean, self.norm_std, self.clip).to(torch.float32)
        action = self.act_limit * torch.tanh(self._spiking_mu(z) if self.spiking else self._mlp_mu(z))
        env = torch.minimum(
            torch.maximum(self.env_offset + self.env_scale * action.to(torch.float64), self.env_low), self.env_high
        )
        return torch.where(finite, env.to(torch.float32), torch.full_like(action, float("nan")))

    def _spiking_mu(self, z: Tensor) -> Tensor:
        c = self.neurons
        act = receptive_fields(z, self.rf_mean, self.rf_std)
        volt, x = torch.zeros_like(act), []
        for _ in range(self.spike_ts):
            volt, spike = encoder_step(volt, act, c)
            x.append(spike)
        for w, b in zip(self.weights, self.biases):
            state, out = c.initial(torch.zeros(z.shape[0], w.shape[0], dtype=z.dtype)), []
            for t in range(self.spike_ts):
                state, fired = c.step(state, x[t] @ w.T + b)
                out.append(fired)
            x = out
        rates = torch.stack(x).mean(0).reshape(z.shape[0], *self.dec_w.shape)
        return population_decode(rates, self.dec_w, self.dec_b)

    def _mlp_mu(self, z: Tensor) -> Tensor:
        act = F.selu if self.activation == "selu" else F.relu
        h = z
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ w.T + b
            if i < len(self.weights) - 1:
                h = act(h)
        return h


def export_onnx(model: Model, path: str | Path, member: int | None = None) -> Path:
    """Write the acting graph of agent ``member`` (default: the selected one) to ``path``: one file, atomically."""
    import onnx

    member = model.agent(member)
    graph = ActingGraph(model, member).eval()
    dummy = torch.zeros(2, model.spec.obs_dim)
    with tempfile.TemporaryDirectory() as scratch, contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's own deprecation notes are not the user's concern
        logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # e.g. "torchvision is not installed"
        torch.onnx.export(  # the exporter reports its passes on stdout
            graph,
            (dummy,),
            str(Path(scratch) / "policy.onnx"),
            input_names=["obs"],
            output_names=["action"],
            dynamic_shapes=({0: torch.export.Dim("batch", min=1)},),
            opset_version=OPSET,
            dynamo=True,
            external_data=False,
        )
        proto = onnx.load(str(Path(scratch) / "policy.onnx"))
    for key, value in metadata(model, member).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.doc_string = "qcsane acting graph: raw observation 'obs' -> action 'action' in the environment's units"
    return atomic_write_bytes(Path(path), proto.SerializeToString())


def metadata(model: Model, member: int) -> dict[str, str]:
    """What the file says of itself (ONNX ``metadata_props``: strings; lists as JSON)."""
    from qcsane.version import __version__

    s, c = model.spec, model.config
    return {
        "qcsane_version": __version__,
        "env_id": s.env_id,
        "obs_dim": str(s.obs_dim),
        "act_dim": str(s.act_dim),
        "action_low": json.dumps(list(s.act_low)),
        "action_high": json.dumps(list(s.act_high)),
        "agent": str(member),
        "n_agents": str(c.n_agents),
        "steps_trained": "unknown" if model.steps_trained is None else str(model.steps_trained),
        "actor": c.actor,
        "spike_ts": str(c.spike_ts),
        "obs_clip": str(model.normalizer.clip),
        "gradient_updates": "unknown" if model.updates is None else str(model.updates),
        **{k: str(v) for k, v in deployment_facts(model).items()},
    }


def verify_onnx(model: Model, path: str | Path, observations: np.ndarray, member: int | None = None) -> dict[str, Any]:
    """onnxruntime's actions against predict's on recorded raw observations, and one-action latencies (1 thread)."""
    from qcsane.deploy import require

    ort = require("onnxruntime")

    member = model.selected if member is None else member
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    obs = np.asarray(observations, dtype=np.float32)
    got = session.run(["action"], {"obs": obs})[0]
    previous, model.selected = model.selected, member
    try:
        want = model.predict(obs.astype(np.float64), deterministic=True)[0]
        one = obs[:1]
        onnx_ms = _median_ms(lambda: session.run(["action"], {"obs": one}))
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            predict_ms = _median_ms(lambda: model.predict(one[0], deterministic=True))
        finally:
            torch.set_num_threads(threads)
    finally:
        model.selected = previous
    return {
        "consumer": f"onnxruntime {ort.__version__}",
        "observations": int(obs.shape[0]),
        "max_abs_action_error": float(np.abs(got - want).max()),
        "actions_within_1e-5": float((np.abs(got - want).max(-1) <= 1e-5).mean()),
        "onnx_latency_ms": onnx_ms,
        "predict_latency_ms": predict_ms,
    }


def _median_ms(fn: Any, repeats: int = 500) -> float:
    for _ in range(50):
        fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples) * 1e3
