"""Quantised policies: the acting path's weights on a signed integer grid, as a chip with 8-bit synapses holds them.

Scheme (:func:`quantize_actor`), per layer and per agent, symmetric (no zero point):

* ``scale = max |W| / (2^(bits-1) - 1)``; ``W_q = round(W / scale)`` in [-(2^(bits-1) - 1), 2^(bits-1) - 1]
  (int8: -127..127), and the network computes with ``W_q * scale``, which is exactly what the
  integer synapses and one multiplier per layer compute;
* the layer's bias on the same grid, ``b_q = round(b / scale)`` (an integer current added to the
  neuron's input every step, in the units of its synapses: what a chip with per-neuron bias
  currents takes; kept in int32 range, not clipped to 8 bits);
* what is quantised: the acting path of a deterministic action. Spiking actor: every spiking
  layer (``snn.*``) and the population decoder; MLP actor: its trunk and mean head. The
  normaliser, the receptive fields and the encoder stay in float on the host (they are the
  host part of the NIR export too); the log-std network is not used by a deterministic action.
* optionally (:func:`quantize_state`) the LIF neurons' current and voltage held in signed fixed
  point, ``bits`` wide with ``frac`` fractional bits, rounded to nearest and saturating, each time
  they are stored (before the threshold sees the voltage): a chip's state registers. Otherwise
  neuron state stays in float32.

The model is changed in place (the float weights are gone from it: quantise a loaded copy).
``qcsane evaluate --quantize int8`` measures the return kept; ``qcsane export --quantize int8``
writes the quantised values (``W_q * scale``, exact in float32) with their scales in the files.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from qcsane.errors import ModelError
from qcsane.model import Model
from qcsane.neurons import Array, NeuronConstants, State, lif_step
from qcsane.nn.actors import SpikingActor

FORMATS = {"int8": 8, "int4": 4}
"""The ``--quantize`` choices and their bit widths."""


def _pairs(model: Model) -> list[tuple[str, str]]:
    """(weight, bias) parameter names of the acting path, input to output."""
    names = dict(model.actor.named_parameters())
    if model.config.actor == "spiking":
        layers = sorted(
            {n.rsplit(".", 1)[0] for n in names if n.startswith("snn.")}, key=lambda n: int(n.split(".")[1])
        )
        return [(f"{layer}.weight", f"{layer}.bias") for layer in layers] + [("decoder_weight", "decoder_bias")]
    trunk = sorted({n.rsplit(".", 1)[0] for n in names if n.startswith("trunk.")}, key=lambda n: int(n.split(".")[-1]))
    return [(f"{layer}.weight", f"{layer}.bias") for layer in trunk] + [("mu_head.weight", "mu_head.bias")]


def quantize_actor(model: Model, fmt: str = "int8") -> dict[str, Any]:
    """Put the acting path's weights and biases on the integer grid, in place; returns the scheme and scales.

    ``scales[layer][agent]`` is the layer's scale for that agent; ``max_abs_weight_change`` the
    largest change of a weight (at most scale / 2).
    """
    if fmt not in FORMATS:
        raise ModelError(f"quantize must be one of {', '.join(FORMATS)}, got {fmt!r}")
    levels = 2 ** (FORMATS[fmt] - 1) - 1
    params = dict(model.actor.named_parameters())
    scales: dict[str, list[float]] = {}
    changes: dict[str, float] = {}
    with torch.no_grad():
        for weight_name, bias_name in _pairs(model):
            w, b = params[weight_name], params[bias_name]
            flat = w.reshape(w.shape[0], -1)  # one scale per agent (the stacked ensemble's first axis)
            scale = flat.abs().amax(1).clamp_min(torch.finfo(w.dtype).tiny) / levels
            view = scale.view(-1, *([1] * (w.dim() - 1)))
            quantized = torch.round(w / view).clamp(-levels, levels) * view
            changes[weight_name] = float((quantized - w).abs().max())
            w.copy_(quantized)
            b.copy_(torch.round(b / scale.view(-1, *([1] * (b.dim() - 1)))) * scale.view(-1, *([1] * (b.dim() - 1))))
            scales[weight_name.rsplit(".", 1)[0] if "." in weight_name else "decoder"] = [float(s) for s in scale]
    model.policy.updated()  # the NumPy acting path reads the new weights
    model.quantization = {
        "format": fmt,
        "bits": FORMATS[fmt],
        "scheme": f"per layer and agent, symmetric: W_q = round(W / scale) in [-{levels}, {levels}], "
        "scale = max|W| / " + str(levels) + "; bias b_q = round(b / scale) on the same grid (int32); the network "
        "computes with W_q * scale; normaliser, receptive fields and encoder in float on the host",
        "scales": scales,
        "max_abs_weight_change": changes,
    }
    return model.quantization


@dataclass(frozen=True)
class FixedPointLIF(NeuronConstants):
    """The published LIF whose current and voltage live in signed fixed point (``bits`` wide, ``frac`` fractional)."""

    bits: int = 16
    """Width of the current and voltage registers, sign included."""
    frac: int = 8
    """Fractional bits: the state's resolution is 2^-frac (the threshold 0.5 is exact from frac 1)."""

    name = "lif-fixed-point"

    def register(self, x: Array) -> Array:
        """x rounded to the grid 2^-frac and saturated to the register's range."""
        one = float(2**self.frac)
        top = float(2 ** (self.bits - 1) - 1)
        if isinstance(x, torch.Tensor):
            return torch.clamp(torch.round(x * one), -top - 1, top) / one
        return np.clip(np.round(x * one), -top - 1, top) / one

    def step(self, state: State, syn: Array) -> tuple[State, Array]:
        cur, volt, fired = lif_step(state[0], state[1], state[2], syn, self, self.register)
        return (cur, volt, fired), fired


def quantize_state(model: Model, bits: int, frac: int) -> dict[str, Any]:
    """Hold the spiking actor's LIF state in fixed point from now on (in place); returns what it records."""
    actor = model.actor
    neurons = getattr(actor, "neurons", None)
    if not isinstance(actor, SpikingActor) or not isinstance(neurons, NeuronConstants):
        raise ModelError("fixed-point neuron state needs a spiking actor of the published LIF neurons")
    if not 2 <= bits <= 32 or not 0 <= frac < bits:
        raise ModelError(f"state bits must be in [2, 32] and its fractional bits in [0, bits), got {bits}, {frac}")
    constants = ("current_decay", "voltage_decay", "threshold", "surrogate_window", "encoder_threshold")
    fixed = replace(FixedPointLIF(bits=bits, frac=frac), **{k: getattr(neurons, k) for k in constants})
    actor.neurons = fixed  # type: ignore[assignment]  # nn.Module.__setattr__ is typed for tensors
    model.policy.rebuilt()  # the NumPy policies hold the neuron model they were made with
    record = {
        "state_bits": bits,
        "state_frac": frac,
        "state": f"current and voltage in signed fixed point Q{bits - frac - 1}.{frac} ({bits} bits): rounded to "
        f"nearest on the grid 2^-{frac} and saturated to [-{2 ** (bits - frac - 1)}, {2 ** (bits - frac - 1)} - "
        f"2^-{frac}] each time they are stored, before the threshold sees the voltage",
    }
    model.quantization = {**(model.quantization or {}), **record}
    return record
