"""PopSAN's encoder and spiking MLP evaluated layer by layer, with a hand-written backward.

Layer l receives layer l-1's spikes at every step, so its synaptic input for all
T = spike_ts steps is one batched matrix product; the cheap elementwise recurrence (the
LIF step of :mod:`qcsane.neurons`) then runs as one kernel inside a custom autograd
function. The function is the published time-step-by-time-step one
(:mod:`qcsane.reference`); ``tests/test_parity.py`` and ``tests/test_reference.py``
hold them equal.

Every function takes a leading ensemble dimension n (one slice per agent); layer inputs
are [n, T, B, N].
"""

from __future__ import annotations

from typing import TypeGuard

import torch
from torch import Tensor

from qcsane.fast.kernels import kernel
from qcsane.fast.mode import EAGER, Mode
from qcsane.neurons import NEURONS, Neuron, NeuronConstants, encoder_step, lif_step, receptive_fields


# ---------------------------------------------------------------------------- layerwise kernels
# Eager or torch.compile'd (see qcsane.fast.kernels).
@kernel
def encoder_forward(
    obs: Tensor, mean: Tensor, std: Tensor, spike_ts: int, c: NeuronConstants, dtype: torch.dtype | None = None
) -> Tensor:
    """Encoder spike trains [n, T, B, obs_dim * pop] for observations [n, B, obs_dim] (in ``dtype``: exact)."""
    act = receptive_fields(obs, mean, std)
    volt = torch.zeros_like(act)
    spikes = []
    for _ in range(spike_ts):
        volt, spike = encoder_step(volt, act, c)
        spikes.append(spike)
    out = torch.stack(spikes, 1)
    return out if dtype is None else out.to(dtype)


def encoder_step_weights(spike_ts: int, threshold: float) -> list[float]:
    """w_t = sum_{j <= t} (1 - th)^j: the encoder's adjoint recurrence summed in closed form.

    u_t = v_{t-1} + a, s_t = H(u_t) (straight-through), v_t = u_t - th s_t gives
    du_t = G_t + (1 - th) du_{t+1} and da = sum_t du_t = sum_t w_t G_t.
    """
    keep = 1.0 - threshold
    return [sum(keep**j for j in range(t + 1)) for t in range(spike_ts)]


@kernel
def encoder_backward(d_act: Tensor, obs: Tensor, mean: Tensor, std: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Gradients of the receptive-field means and widths, and of the observations, given that of their
    activity d_act [n, B, obs * pop].

    a = :func:`~qcsane.neurons.receptive_fields`: da/dm = a (o - m) / s^2 = -da/do, da/ds = a (o - m)^2 / s^3.
    The observations' gradient is what an attack on the network input follows.
    """
    diff = obs.unsqueeze(-1) - mean.unsqueeze(1)  # [n, B, obs_dim, pop]
    inv_var = 1.0 / std.unsqueeze(1).pow(2)
    act = receptive_fields(obs, mean, std).view_as(diff)
    d_mean = d_act.view_as(act) * act * diff * inv_var
    return d_mean.sum(1), (d_mean * diff / std.unsqueeze(1)).sum(1), -d_mean.sum(-1)


@kernel
def lif_forward(
    syn: Tensor, bias: Tensor, c: NeuronConstants, dtype: torch.dtype | None = None
) -> tuple[Tensor, Tensor]:
    """Spikes (in ``dtype``: exact) and membrane voltages [n, T, B, N] of LIF neurons given W x_t and b [n, N]."""
    bias = bias.unsqueeze(1)
    cur = torch.zeros_like(syn[:, 0], dtype=bias.dtype)  # neuron state in the parameters' precision
    volt = torch.zeros_like(cur)
    spike = torch.zeros_like(cur)
    volts, spikes = [], []
    for t in range(syn.shape[1]):
        cur, volt, spike = lif_step(cur, volt, spike, syn[:, t] + bias, c)
        volts.append(volt)
        spikes.append(spike)
    out = torch.stack(spikes, 1)
    return out if dtype is None else out.to(dtype), torch.stack(volts, 1)


@kernel
def lif_spikes(syn: Tensor, bias: Tensor, c: NeuronConstants, dtype: torch.dtype | None = None) -> Tensor:
    """The spikes of :func:`lif_forward` alone (compiled, the voltages are never written)."""
    return lif_forward.fn(syn, bias, c, dtype)[0]


@kernel
def lif_backward(
    grad: Tensor, volts: Tensor, c: NeuronConstants, step_weights: list[float] | None, dtype: torch.dtype | None = None
) -> list[Tensor]:
    """Gradients of the synaptic input [n, T, B, N] (in ``dtype``) and of the bias [n, N] given that of the spikes.

    v_{t+1} = b v_t (1 - s_t) + c_{t+1}: the reset term carries gradient to s_t as in the
    published code. With g_t the rectangular surrogate at v_t (and s_t = H(v_t - th)):
      dv_t = g_t G_t + b (1 - s_t - g_t v_t) dv_{t+1};   dI_t = dc_t = dv_t + a dc_{t+1}
    With ``step_weights`` w_t, also sum_t w_t dI_t [n, B, N] (the first layer's, see
    :func:`encoder_step_weights`).
    """
    grad = grad.to(volts.dtype)  # a bf16 product's result is upcast here, fused
    surrogate = ((volts - c.threshold).abs() < c.surrogate_window).to(grad.dtype)
    spikes = volts.gt(c.threshold).to(grad.dtype)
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
    out.reverse()
    d_syn = torch.stack(out, 1)
    result = [d_syn if dtype is None else d_syn.to(dtype), d_syn.sum((1, 2))]
    if step_weights is not None:
        weighted = out[0] * step_weights[0]
        for t in range(1, T):
            weighted = weighted + out[t] * step_weights[t]
        result.append(weighted)
    return result


# ---------------------------------------------------------------------------- the layerwise mean path
def _layerwise(
    obs: Tensor,
    mean: Tensor,
    std: Tensor,
    layers: list[tuple[Tensor, Tensor]],
    spike_ts: int,
    c: NeuronConstants,
    mode: Mode,
    keep: bool,
) -> tuple[Tensor, Tensor, list[Tensor]]:
    """Output rates, every population's spike count per member [n, P], and (``keep``) what the backward needs."""
    x = encoder_forward(mode.compiled, obs, mean, std, spike_ts, c, mode.operand_dtype)
    saved = [x] if keep else []
    counts = [_count(x)]
    for weight, bias in layers:
        # the input of every step at once: one batched product over all T * B rows
        n, T, B, K = x.shape
        syn = mode.bmm(x.reshape(n, T * B, K), weight.transpose(1, 2)).view(n, T, B, -1)
        if keep:
            x, volts = lif_forward(mode.compiled, syn, bias, c, mode.operand_dtype)
            saved += [volts, x]  # the spikes are the next layer's input
        else:
            x = lif_spikes(mode.compiled, syn, bias, c, mode.operand_dtype)
        counts.append(_count(x))
    return _mean32(x, 1), torch.stack(counts, -1), saved[:-1]  # the output spikes are not needed again


def _mean32(x: Tensor, *dims: int) -> Tensor:
    """Mean over ``dims`` in float32: spikes may be bf16 (exact), their means would not be."""
    if x.dtype == torch.float32 or x.dtype == torch.float64:
        return x.mean(dims)
    return x.mean(dims, dtype=torch.float32)


def _count(trains: Tensor) -> Tensor:
    """Spikes of each member [n] in trains [n, T, B, N], in float32 at least: a sum of zeros and ones, exact (below
    2^24 spikes), so a mean made from counts is the mean of the spikes to the last bit, however it is grouped."""
    low = trains.dtype not in (torch.float32, torch.float64)
    return trains.sum((1, 2, 3), dtype=torch.float32) if low else trains.sum((1, 2, 3))


class _LayerwiseMeanPath(torch.autograd.Function):
    """Encoder and spiking MLP over all T steps, layer by layer; the backward written out.

    Per layer the backward is the adjoint LIF recurrence (one kernel) and two batched
    products; the encoder's is its own kernel. With ``rate_grad`` the populations' spike counts
    are differentiable too (a firing penalty's): a count is the sum of its spikes, so each
    spike's gradient gains its count's, and the recurrence carries it back.
    """

    @staticmethod
    def forward(ctx, obs, mean, std, spike_ts: int, c: NeuronConstants, mode: Mode, rate_grad: bool, *params):  # type: ignore[override]
        layers = list(zip(params[0::2], params[1::2]))
        out, rates, saved = _layerwise(obs, mean, std, layers, spike_ts, c, mode, keep=True)
        ctx.save_for_backward(obs, mean, std, *params, *saved)
        ctx.setup = (len(layers), c, mode, rate_grad)
        if not rate_grad:
            ctx.mark_non_differentiable(rates)
        return out, rates

    @staticmethod
    def backward(ctx, grad_out: Tensor, grad_counts: Tensor):  # type: ignore[override]
        n_layers, c, mode, rate_grad = ctx.setup
        obs, mean, std, *rest = ctx.saved_tensors
        params, saved = rest[: 2 * n_layers], rest[2 * n_layers :]
        T = saved[0].shape[1]
        # out = mean over T of the output spikes
        grad = (grad_out / T).unsqueeze(1).expand(-1, T, -1, -1)
        grads: list[Tensor | None] = []
        for i in reversed(range(n_layers)):
            weight, x, volts = params[2 * i], saved[2 * i], saved[2 * i + 1]
            n, T, B, K = x.shape
            if rate_grad:  # population i + 1 is this layer's output
                grad = grad + grad_counts[:, i + 1].view(-1, 1, 1, 1).to(grad.dtype)
            weights = encoder_step_weights(T, c.encoder_threshold) if i == 0 else None
            d_syn, d_bias, *weighted = lif_backward(
                mode.compiled, grad.contiguous(), volts, c, weights, mode.operand_dtype
            )
            rows = d_syn.view(n, T * B, -1)
            # a weight's gradient only where asked for: an attack differentiates in the observation alone
            needs_w, needs_b = ctx.needs_input_grad[7 + 2 * i : 9 + 2 * i]
            d_weight = mode.bmm(rows.transpose(1, 2), x.reshape(n, T * B, K)).to(weight.dtype) if needs_w else None
            grads = [d_weight, d_bias if needs_b else None, *grads]
            if i > 0:
                grad = mode.bmm(rows, weight).view(n, T, B, K)
        # the encoder only needs sum_t w_t dx_t = (sum_t w_t dI_t) W: one product over B rows, not T * B
        d_act = mode.bmm(weighted[0], params[0])
        if rate_grad:  # every encoder spike's count gradient, through the same weights w_t
            w = sum(encoder_step_weights(T, c.encoder_threshold))
            d_act = d_act + grad_counts[:, 0].view(-1, 1, 1).to(d_act.dtype) * w
        d_mean, d_std, d_obs = encoder_backward(mode.compiled, d_act, obs, mean, std)
        return d_obs if ctx.needs_input_grad[0] else None, d_mean, d_std, None, None, None, None, *grads


def layerwise_mean_path(
    obs: Tensor,
    mean: Tensor,
    std: Tensor,
    layers: list[tuple[Tensor, Tensor]],
    spike_ts: int,
    c: NeuronConstants = NEURONS,
    mode: Mode = EAGER,
    rate_grad: bool = False,
) -> tuple[Tensor, Tensor]:
    """PopSAN's encoder and spiking MLP evaluated layer by layer.

    obs [n, B, obs_dim]; mean, std [n, obs_dim, pop]; layers [(weight [n, out, in], bias [n, out])].
    Returns the output population's firing rates [n, B, out] and every population's spike count
    (encoder, each layer) per member [n, 1 + len(layers)], with gradient only when ``rate_grad``.
    ``mode`` says how kernels and products execute. Differentiable in the parameters and in ``obs``.
    """
    params = [t for layer in layers for t in layer]
    if torch.is_grad_enabled() and any(t.requires_grad for t in (obs, mean, std, *params)):
        return _LayerwiseMeanPath.apply(obs, mean, std, spike_ts, c, mode, rate_grad, *params)
    out, rates, _ = _layerwise(obs, mean, std, layers, spike_ts, c, mode, keep=False)
    return out, rates


def autograd_mean_path(
    obs: Tensor,
    mean: Tensor,
    std: Tensor,
    layers: list[tuple[Tensor, Tensor]],
    spike_ts: int,
    neuron: Neuron,
    mode: Mode = EAGER,
    rate_grad: bool = False,
) -> tuple[Tensor, Tensor]:
    """The function of :func:`layerwise_mean_path` for any neuron model, written as plain time steps under autograd.

    The gradient is autograd's through the neuron's own step and :func:`qcsane.neurons.fire`'s
    surrogate; for the published LIF it is the fused path's (``tests/test_neurons.py``).
    """

    def count(trains: Tensor) -> Tensor:
        return _count(trains if rate_grad else trains.detach())

    act = receptive_fields(obs, mean, std)
    volt, trains = torch.zeros_like(act), []
    for _ in range(spike_ts):
        volt, fired = encoder_step(volt, act, neuron)
        trains.append(fired)
    x = torch.stack(trains, 1)
    counts = [count(x)]
    for weight, bias in layers:
        n, T, B, K = x.shape
        syn = mode.bmm(x.reshape(n, T * B, K), weight.transpose(1, 2)).view(n, T, B, -1)
        drive = syn + bias[:, None, None, :]
        state, trains = neuron.initial(drive[:, 0]), []
        for t in range(T):
            state, fired = neuron.step(state, drive[:, t])
            trains.append(fired)
        x = torch.stack(trains, 1)
        counts.append(count(x))
    return _mean32(x, 1), torch.stack(counts, -1)


def fused(neuron: Neuron) -> TypeGuard[NeuronConstants]:
    """Whether the fused kernels compute ``neuron`` (the published LIF); any other model runs on autograd."""
    return neuron.fast and isinstance(neuron, NeuronConstants)
