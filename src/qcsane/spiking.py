"""Spiking neurons of PopSAN: the regular-spike population encoder and current-based LIF.

Every function takes a leading ensemble dimension n (one slice per agent) and a time
dimension T = spike_ts. Two evaluation orders compute the same function:

* ``layerwise`` (the fast default): layer l receives layer l-1's spikes at every step,
  so its synaptic input for all T steps is one matrix product; the cheap elementwise
  recurrence then runs inside a custom autograd function with a hand-written backward.
* ``stepwise`` (the published order): one time step at a time through every layer, with
  autograd through surrogate spike functions. Kept as the reference the fast path is
  tested against.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor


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


# ---------------------------------------------------------------------------- surrogates
class _RectSpike(torch.autograd.Function):
    """Heaviside spike with the rectangular surrogate 1[|v - threshold| < window]."""

    @staticmethod
    def forward(ctx, volt: Tensor, threshold: float, window: float) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(volt)
        ctx.threshold, ctx.window = threshold, window
        return volt.gt(threshold).to(volt.dtype)

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        (volt,) = ctx.saved_tensors
        return grad * ((volt - ctx.threshold).abs() < ctx.window).to(grad.dtype), None, None


class _StraightThroughSpike(torch.autograd.Function):
    """Heaviside spike whose gradient passes straight through (the encoder's pseudo-gradient)."""

    @staticmethod
    def forward(ctx, volt: Tensor, threshold: float) -> Tensor:  # type: ignore[override]
        return volt.gt(threshold).to(volt.dtype)

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        return grad, None


def rect_spike(volt: Tensor, c: NeuronConstants = NEURONS) -> Tensor:
    """LIF spike with the rectangular surrogate gradient."""
    return _RectSpike.apply(volt, c.threshold, c.surrogate_window)


def straight_through_spike(volt: Tensor, c: NeuronConstants = NEURONS) -> Tensor:
    """Encoder spike with the straight-through gradient."""
    return _StraightThroughSpike.apply(volt, c.encoder_threshold)


# ---------------------------------------------------------------------------- encoder
def receptive_fields(obs: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """Gaussian receptive-field activity a = exp(-(o - mean)^2 / 2 std^2).

    obs [n, B, obs_dim]; mean, std [n, obs_dim, pop] -> [n, B, obs_dim * pop].
    """
    act = torch.exp(-(1.0 / 2.0) * (obs.unsqueeze(-1) - mean.unsqueeze(1)).pow(2) / std.unsqueeze(1).pow(2))
    return act.flatten(-2)


class _EncoderLayerwise(torch.autograd.Function):
    """Regular spike trains for all T steps with the adjoint recurrence written out."""

    @staticmethod
    def forward(ctx, act: Tensor, spike_ts: int, threshold: float) -> Tensor:  # type: ignore[override]
        volt = torch.zeros_like(act)
        spikes = act.new_empty((act.shape[0], spike_ts) + act.shape[1:])
        for t in range(spike_ts):
            volt = volt + act
            spikes[:, t] = volt.gt(threshold)
            volt = volt - spikes[:, t] * threshold
        ctx.threshold = threshold
        return spikes

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        # u_t = v_{t-1} + a, s_t = H(u_t) (straight-through), v_t = u_t - th s_t
        # => du_t = G_t + (1 - th) du_{t+1}; da = sum_t du_t
        keep = 1.0 - ctx.threshold
        du = grad[:, -1].clone()
        total = du.clone()
        for t in range(grad.shape[1] - 2, -1, -1):
            du = grad[:, t] + keep * du
            total += du
        return total, None, None


def encode(act: Tensor, spike_ts: int, layerwise: bool = True, c: NeuronConstants = NEURONS) -> Tensor:
    """Deterministic regular spike trains [n, T, B, N] from receptive-field activity [n, B, N]."""
    if layerwise:
        return _EncoderLayerwise.apply(act, spike_ts, c.encoder_threshold)
    volt = torch.zeros_like(act)
    out = []
    for _ in range(spike_ts):
        volt = volt + act
        spike = straight_through_spike(volt, c)
        volt = volt - spike * c.encoder_threshold
        out.append(spike)
    return torch.stack(out, 1)


# ---------------------------------------------------------------------------- LIF
def lif_forward(syn: Tensor, c: NeuronConstants) -> tuple[Tensor, Tensor]:
    """Spikes and membrane voltages [n, T, B, N] of LIF neurons given their synaptic input."""
    cur = torch.zeros_like(syn[:, 0])
    volt = torch.zeros_like(cur)
    spike = torch.zeros_like(cur)
    volts, spikes = [], []
    for t in range(syn.shape[1]):
        cur = cur * c.current_decay + syn[:, t]
        volt = volt * c.voltage_decay * (1.0 - spike) + cur
        spike = volt.gt(c.threshold).to(syn.dtype)
        volts.append(volt)
        spikes.append(spike)
    return torch.stack(spikes, 1), torch.stack(volts, 1)


def lif_backward(grad: Tensor, volts: Tensor, spikes: Tensor, c: NeuronConstants) -> Tensor:
    """Gradient of the synaptic input given the gradient of the spikes (the adjoint recurrence).

    v_{t+1} = b v_t (1 - s_t) + c_{t+1}: the reset term carries gradient to s_t as in the
    published code. With g_t the rectangular surrogate at v_t:
      dv_t = g_t G_t + b (1 - s_t - g_t v_t) dv_{t+1};   dI_t = dc_t = dv_t + a dc_{t+1}
    """
    surrogate = ((volts - c.threshold).abs() < c.surrogate_window).to(grad.dtype)
    coeff = c.voltage_decay * (1.0 - spikes - surrogate * volts)
    grad_g = grad * surrogate
    T = grad.shape[1]
    dv = grad_g[:, T - 1]
    dc = dv
    out = [dc]
    for t in range(T - 2, -1, -1):
        dv = grad_g[:, t] + coeff[:, t] * dv
        dc = dv + c.current_decay * dc
        out.append(dc)
    return torch.stack(out[::-1], 1)


_COMPILED: dict[str, Any] = {}
_COMPILE_FAILED: list[str] = []  # set once torch.compile has failed here: eager from then on


def _run_kernel(name: str, compiled: bool, *args: Any) -> Tensor:
    """Call the eager function, or its torch.compile'd (fused, one pass over memory) version.

    Where compilation is unavailable (no C++ compiler, no Triton for the GPU) the first
    failure is reported once as a warning and the eager function, the same math, is used.
    """
    fn: Any = {"forward": lif_forward, "backward": lif_backward}[name]
    if not compiled or _COMPILE_FAILED:
        return fn(*args)
    if name not in _COMPILED:
        _COMPILED[name] = torch.compile(fn, fullgraph=True, dynamic=None)  # type: ignore[call-overload]
    try:
        return _COMPILED[name](*args)
    except Exception as exc:  # noqa: BLE001 - any compiler failure; a real bug re-raises eagerly below
        _COMPILE_FAILED.append(repr(exc))
        warnings.warn(f"torch.compile of the LIF kernels failed, using eager kernels: {exc!r:.300}", stacklevel=2)
        return fn(*args)


class _LIFLayerwise(torch.autograd.Function):
    """Current-based LIF over all T steps given the synaptic input of every step."""

    @staticmethod
    def forward(ctx, syn: Tensor, c: NeuronConstants, compiled: bool) -> Tensor:  # type: ignore[override]
        spikes, volts = _run_kernel("forward", compiled, syn, c)
        ctx.save_for_backward(volts, spikes)
        ctx.c, ctx.compiled = c, compiled
        return spikes

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        volts, spikes = ctx.saved_tensors
        return _run_kernel("backward", ctx.compiled, grad.contiguous(), volts, spikes, ctx.c), None, None


def lif_layerwise(syn: Tensor, c: NeuronConstants = NEURONS, compiled: bool = False) -> Tensor:
    """Spikes [n, T, B, N] of a LIF population given its synaptic input [n, T, B, N].

    ``compiled`` runs the recurrences through torch.compile (about 8x faster on a CPU
    after a one-off compilation of 10-30 s); the function is the same. Only passes that
    are differentiated use it: forward-only passes (targets, acting, test episodes) come
    in many batch shapes, each of which would be another compilation.
    """
    return _LIFLayerwise.apply(syn, c, compiled and torch.is_grad_enabled() and syn.requires_grad)


def lif_step(syn: Tensor, state: tuple[Tensor, Tensor, Tensor], c: NeuronConstants = NEURONS):
    """One LIF time step as published: returns the new (current, voltage, spike)."""
    cur, volt, spike = state
    cur = cur * c.current_decay + syn
    volt = volt * c.voltage_decay * (1.0 - spike) + cur
    spike = rect_spike(volt, c)
    return cur, volt, spike
