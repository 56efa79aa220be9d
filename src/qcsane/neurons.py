"""PopSAN's neurons, defined once: the constants, the encoder's step and the LIF step.

These are the definitions every execution path calls: the fused kernels of
:mod:`qcsane.fast` (torch, eager or compiled) and the NumPy acting path use the same
functions, written with plain arithmetic so they accept torch tensors and NumPy arrays
alike. :mod:`qcsane.reference` writes them out again on purpose, independently, as the
specification the fast paths are tested against.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch

Array = TypeVar("Array", torch.Tensor, np.ndarray)


@dataclass(frozen=True)
class NeuronConstants:
    """Constants of the published PopSAN neurons, named after their physics."""

    current_decay: float = 0.5
    """Synaptic current kept from one step to the next."""
    voltage_decay: float = 0.75
    """Membrane voltage kept from one step to the next (before the reset by a spike)."""
    threshold: float = 0.5
    """Membrane voltage above which a LIF neuron spikes."""
    surrogate_window: float = 0.5
    """Half-width of the rectangular surrogate gradient around the threshold."""
    encoder_threshold: float = 0.999
    """Threshold (and subtractive reset) of the regular-spike encoder neurons."""


NEURONS = NeuronConstants()


def heaviside(x: Array, threshold: float) -> Array:
    """1 where x > threshold, else 0, in x's dtype (a spike)."""
    if isinstance(x, torch.Tensor):
        return x.gt(threshold).to(x.dtype)
    return (x > threshold).astype(x.dtype)


def _exp(x: Any) -> Any:
    return torch.exp(x) if isinstance(x, torch.Tensor) else np.exp(x)


def receptive_fields(obs: Array, mean: Array, std: Array) -> Array:
    """Gaussian receptive-field activity a = exp(-(o - mean)^2 / 2 std^2), flattened per observation.

    obs [..., B, obs_dim]; mean, std [..., obs_dim, pop] -> [..., B, obs_dim * pop].
    """
    act = _exp(-(1.0 / 2.0) * (obs[..., None] - mean[..., None, :, :]) ** 2 / std[..., None, :, :] ** 2)
    return act.reshape(*act.shape[:-2], -1)


def encoder_step(volt: Array, act: Array, c: NeuronConstants = NEURONS) -> tuple[Array, Array]:
    """One step of the regular-spike encoder: v += a; s = H(v - th); v -= th s. Returns (v, s)."""
    volt = volt + act
    spike = heaviside(volt, c.encoder_threshold)
    return volt - spike * c.encoder_threshold, spike


def population_decode(rates: Array, weight: Array, bias: Array) -> Array:
    """The population decoder: each action a weighted sum of its neurons' firing rates, plus a bias.

    rates [..., act_dim, pop], weight [..., act_dim, pop], bias [..., act_dim] (broadcasting) -> [..., act_dim];
    published as a grouped Conv1d with one group per action.
    """
    return (rates * weight).sum(-1) + bias


def lif_step(
    cur: Array, volt: Array, spike: Array, syn: Array, c: NeuronConstants = NEURONS
) -> tuple[Array, Array, Array]:
    """One step of the current-based LIF neuron as published; ``syn`` = W x_t + b.

    c_t = 0.5 c_{t-1} + syn_t;  v_t = 0.75 v_{t-1} (1 - s_{t-1}) + c_t;  s_t = H(v_t - 0.5).
    Returns the new (current, voltage, spike).
    """
    cur = cur * c.current_decay + syn
    volt = volt * c.voltage_decay * (1.0 - spike) + cur
    return cur, volt, heaviside(volt, c.threshold)
