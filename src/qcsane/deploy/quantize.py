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
  Neuron state stays in float32 (fixed-point state is not modelled).

The model is changed in place (the float weights are gone from it: quantise a loaded copy).
``qcsane evaluate --quantize int8`` measures the return kept; ``qcsane export --quantize int8``
writes the quantised values (``W_q * scale``, exact in float32) with their scales in the files.
"""

from __future__ import annotations

from typing import Any

import torch

from qcsane.errors import ModelError
from qcsane.model import Model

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
    if model.acting is not None:
        model.acting.updated()  # the NumPy acting path reads the new weights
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
