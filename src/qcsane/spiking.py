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

from dataclasses import dataclass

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
class _LIFLayerwise(torch.autograd.Function):
    """Current-based LIF over all T steps given the synaptic input of every step.

    Written for few, large elementwise operators (the cost on a CPU is memory traffic):
    the forward writes voltages and spikes straight into their [n, T, B, N] buffers, and
    the backward folds the surrogate and reset terms into one coefficient per step.
    """

    @staticmethod
    def forward(ctx, syn: Tensor, c: NeuronConstants) -> Tensor:  # type: ignore[override]
        volts = torch.empty_like(syn)
        fired = torch.empty(syn.shape, dtype=torch.bool, device=syn.device)
        cur = syn[:, 0].clone()
        torch.add(cur, 0.0, out=volts[:, 0])  # c_0 = I_0, v_0 = c_0 (states start at zero)
        torch.gt(volts[:, 0], c.threshold, out=fired[:, 0])
        for t in range(1, syn.shape[1]):
            cur = torch.add(syn[:, t], cur, alpha=c.current_decay)
            keep = torch.where(fired[:, t - 1], 0.0, c.voltage_decay)  # b (1 - s_{t-1})
            torch.addcmul(cur, volts[:, t - 1], keep, out=volts[:, t])
            torch.gt(volts[:, t], c.threshold, out=fired[:, t])
        ctx.save_for_backward(volts, fired)
        ctx.c = c
        return fired.to(syn.dtype)

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        # v_{t+1} = b v_t (1 - s_t) + c_{t+1}: the reset term carries gradient to s_t as in
        # the published code. With g_t the surrogate:
        #   dv_t = g_t G_t + b (1 - s_t - g_t v_t) dv_{t+1};  dI_t = dc_t = dv_t + a dc_{t+1}
        volts, fired = ctx.saved_tensors
        c = ctx.c
        surrogate = (volts - c.threshold).abs_().lt_(c.surrogate_window).to(grad.dtype)
        coeff = torch.addcmul((~fired).to(grad.dtype), surrogate, volts, value=-1.0).mul_(c.voltage_decay)
        grad_g = grad * surrogate
        d_syn = torch.empty_like(grad)
        T = grad.shape[1]
        dv = grad_g[:, T - 1]
        d_syn[:, T - 1] = dv
        for t in range(T - 2, -1, -1):
            dv = torch.addcmul(grad_g[:, t], dv, coeff[:, t])
            torch.add(dv, d_syn[:, t + 1], alpha=c.current_decay, out=d_syn[:, t])
        return d_syn, None


def lif_layerwise(syn: Tensor, c: NeuronConstants = NEURONS) -> Tensor:
    """Spikes [n, T, B, N] of a LIF population given its synaptic input [n, T, B, N]."""
    return _LIFLayerwise.apply(syn, c)


def lif_step(syn: Tensor, state: tuple[Tensor, Tensor, Tensor], c: NeuronConstants = NEURONS):
    """One LIF time step as published: returns the new (current, voltage, spike)."""
    cur, volt, spike = state
    cur = cur * c.current_decay + syn
    volt = volt * c.voltage_decay * (1.0 - spike) + cur
    spike = rect_spike(volt, c)
    return cur, volt, spike
