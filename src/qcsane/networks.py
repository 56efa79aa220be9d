"""Ensembles of networks stored as stacked weights: one batched product per layer.

Every module here holds ``members`` independent networks (the n agents, or the m
critics) as parameters with a leading member dimension, so an ensemble is evaluated in
one ``baddbmm`` per layer instead of one module call per member. Adam is elementwise, so
optimising the stacked parameters is the same as optimising each member on its own.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from qcsane.dense import dense_layer
from qcsane.spiking import (
    NEURONS,
    NeuronConstants,
    encode_stepwise,
    encoder_forward,
    layerwise_mean_path,
    lif_step,
    receptive_fields,
)

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


def pick(param: Tensor, member: int | None) -> Tensor:
    """The whole stack, or one member kept as a stack of one (a view: optimiser steps show through)."""
    return param if member is None else param[member : member + 1]


def affine(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """x W^T + b for every member: x [members, M, in], weight [members, out, in], bias [members, out]."""
    return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))


class StackedLinear(nn.Module):
    """``members`` independent affine maps, weight [members, out, in] (nn.Linear layout per member)."""

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        # nn.Linear's default initialisation, U(-1/sqrt(in), 1/sqrt(in)), for each member.
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(members, out_features, in_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, out_features).uniform_(-bound, bound))

    def forward(self, x: Tensor, member: int | None = None) -> Tensor:
        """x [members, M, in] -> [members, M, out]; with ``member``, that member alone (x [1, M, in])."""
        return affine(x, pick(self.weight, member), pick(self.bias, member))


class StackedMLP(nn.Module):
    """An ensemble of MLPs; hidden layers use ``activation``, the output is linear.

    ``compiled`` fuses each hidden layer's bias and activation (forward and backward) with
    torch.compile; the function is the same.
    """

    def __init__(
        self,
        members: int,
        sizes: Sequence[int],
        activation: str,
        final_activation: bool = False,
        compiled: bool = False,
    ) -> None:
        super().__init__()
        self.layers = nn.ModuleList(StackedLinear(members, i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        self.activation = activation
        self.final_activation = final_activation
        self.compiled = compiled

    @property
    def linear_layers(self) -> list[StackedLinear]:
        return [cast(StackedLinear, layer) for layer in self.layers]

    def forward(
        self, x: Tensor, member: int | None = None, compiled: bool | None = None, frozen: bool = False
    ) -> Tensor:
        """``frozen``: treat the weights as constants (gradients flow to x only)."""
        fused = self.compiled if compiled is None else compiled
        last = len(self.layers) - 1
        for i, layer in enumerate(self.linear_layers):
            weight, bias = pick(layer.weight, member), pick(layer.bias, member)
            if frozen:
                weight, bias = weight.detach(), bias.detach()
            if i < last or self.final_activation:
                x = dense_layer(x, weight, bias, self.activation, fused)
            else:
                x = affine(x, weight, bias)
        return x


def squashed_gaussian(
    mu: Tensor,
    log_std: Tensor,
    eps: Tensor | None,
    act_limit: float | Tensor,
    deterministic: bool,
    with_logprob: bool,
) -> tuple[Tensor, Tensor | None]:
    """tanh-squashed Gaussian sample a = act_limit tanh(mu + std eps) and its log-probability."""
    log_std = torch.clamp(log_std, LOG_STD_MIN, LOG_STD_MAX)
    std = torch.exp(log_std)
    if deterministic:
        u = mu
    else:
        u = mu + std * (torch.randn_like(mu) if eps is None else eps)
    logp = None
    if with_logprob:
        # torch.distributions.Normal.log_prob, written out so the rounding matches the published code
        logp = (-((u - mu) ** 2) / (2 * std**2) - torch.log(std) - math.log(math.sqrt(2 * math.pi))).sum(-1)
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
    return act_limit * torch.tanh(u), logp


class Actor(nn.Module):
    """Common interface of the actor ensembles: the mean path, the log-std path and sampling."""

    members: int
    act_limit: float | Tensor
    compiled: bool = False
    """Use the torch.compile'd kernels in passes with gradient (and in :meth:`compiled_inference`)."""
    _compile_no_grad: bool = False

    def set_act_limit(self, act_limit: float | Tensor) -> None:
        """A scalar bound, or one per action dimension (kept as a buffer so it follows .to())."""
        if isinstance(act_limit, Tensor):
            self.register_buffer("act_limit", act_limit.clone().float())
        else:
            self.act_limit = float(act_limit)

    def mean_and_log_std(self, obs: Tensor, member: int | None = None) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    @contextlib.contextmanager
    def compiled_inference(self) -> Iterator[None]:
        """Also fuse the passes without gradient (the update's target action: one fixed shape).

        Off by default because acting and test episodes come in many batch shapes, each of
        which would cost another compilation.
        """
        previous, self._compile_no_grad = self._compile_no_grad, self.compiled
        try:
            yield
        finally:
            self._compile_no_grad = previous

    def _use_compiled(self) -> bool:
        return self.compiled and (torch.is_grad_enabled() or self._compile_no_grad)

    def forward(
        self,
        obs: Tensor,
        eps: Tensor | None = None,
        deterministic: bool = False,
        with_logprob: bool = True,
        member: int | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """obs [members, B, obs_dim] (or [B, obs_dim], shared) -> action [members, B, act], logp [members, B].

        With ``member`` only that agent runs and the leading dimension is 1.
        """
        if obs.dim() == 2:
            obs = obs.expand(self.members if member is None else 1, *obs.shape)
        mu, log_std = self.mean_and_log_std(obs, member)
        return squashed_gaussian(mu, log_std, eps, self.act_limit, deterministic, with_logprob)

    def mean_path_parameters(self) -> list[nn.Parameter]:
        """Parameters trained at actor_lr."""
        raise NotImplementedError

    def log_std_parameters(self) -> list[nn.Parameter]:
        """Parameters trained at log_std_lr."""
        raise NotImplementedError


class SpikingActor(Actor):
    """PopSAN: population encoder -> LIF spiking MLP -> population decoder (mu); MLP log-std."""

    def __init__(
        self,
        members: int,
        obs_dim: int,
        act_dim: int,
        act_limit: float = 1.0,
        encoder_pop_dim: int = 10,
        decoder_pop_dim: int = 10,
        hidden_sizes: Sequence[int] = (256, 256),
        spike_ts: int = 5,
        mean_range: tuple[float, float] = (-3.0, 3.0),
        encoder_std: float = math.sqrt(0.15),
        activation: str = "selu",
        layerwise: bool = True,
        neurons: NeuronConstants = NEURONS,
        compiled: bool = False,
    ) -> None:
        super().__init__()
        self.members, self.obs_dim, self.act_dim = members, obs_dim, act_dim
        self.set_act_limit(act_limit)
        self.decoder_pop_dim, self.spike_ts, self.neurons = decoder_pop_dim, spike_ts, neurons
        self.layerwise, self.compiled = layerwise, compiled
        means = torch.linspace(mean_range[0], mean_range[1], encoder_pop_dim) if encoder_pop_dim > 1 else None
        if means is None:
            means = torch.tensor([float(mean_range[0])])
        self.encoder_mean = nn.Parameter(means.expand(members, obs_dim, encoder_pop_dim).clone())
        self.encoder_std = nn.Parameter(torch.full((members, obs_dim, encoder_pop_dim), float(encoder_std)))
        sizes = [obs_dim * encoder_pop_dim, *hidden_sizes, act_dim * decoder_pop_dim]
        self.snn = nn.ModuleList(StackedLinear(members, i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        bound = 1.0 / math.sqrt(decoder_pop_dim)  # nn.Conv1d default for a grouped kernel of decoder_pop_dim
        self.decoder_weight = nn.Parameter(torch.empty(members, act_dim, decoder_pop_dim).uniform_(-bound, bound))
        self.decoder_bias = nn.Parameter(torch.empty(members, act_dim).uniform_(-bound, bound))
        self.log_std_net = StackedMLP(members, [obs_dim, *hidden_sizes, act_dim], activation)
        self.last_firing_rates: list[Tensor] = []

    @property
    def snn_layers(self) -> list[StackedLinear]:
        """The spiking network's synapses, input to output population."""
        return [cast(StackedLinear, layer) for layer in self.snn]

    # -- the spiking mean path
    def _receptive_fields(self, member: int | None) -> tuple[Tensor, Tensor]:
        return pick(self.encoder_mean, member), pick(self.encoder_std, member)

    def encoder_spikes(self, obs: Tensor, member: int | None = None) -> Tensor:
        """Encoder spike trains [members, T, B, obs_dim * pop] (layerwise: for inspection, no gradient)."""
        mean, std = self._receptive_fields(member)
        if self.layerwise:
            with torch.no_grad():
                return encoder_forward(obs, mean, std, self.spike_ts, self.neurons.encoder_threshold)
        return encode_stepwise(receptive_fields(obs, mean, std), self.spike_ts, self.neurons)

    def output_rates(self, obs: Tensor, member: int | None = None) -> Tensor:
        """Firing rates [members, B, act_dim * pop] of the output population."""
        if self.layerwise:
            layers = [(pick(layer.weight, member), pick(layer.bias, member)) for layer in self.snn_layers]
            mean, std = self._receptive_fields(member)
            out, layer_rates = layerwise_mean_path(
                obs, mean, std, layers, self.spike_ts, self.neurons, self._use_compiled()
            )
            self.last_firing_rates = list(layer_rates.unbind(0))
            return out
        spikes = self.encoder_spikes(obs, member)
        n, T, B, _ = spikes.shape
        widths = [int(layer.bias.shape[1]) for layer in self.snn_layers]
        states = [(spikes.new_zeros(n, B, w), spikes.new_zeros(n, B, w), spikes.new_zeros(n, B, w)) for w in widths]
        out = spikes.new_zeros(n, B, widths[-1])
        total = [spikes.new_zeros(()) for _ in widths]
        for t in range(T):
            x = spikes[:, t]
            for i, layer in enumerate(self.snn_layers):
                states[i] = lif_step(layer(x, member), states[i], self.neurons)
                x = states[i][2]
                total[i] = total[i] + x.detach().mean()
            out = out + x
        out = out / T
        rates = [r / T for r in total]
        self.last_firing_rates = rates
        return out

    def mean_and_log_std(self, obs: Tensor, member: int | None = None) -> tuple[Tensor, Tensor]:
        rates = self.output_rates(obs, member)
        n, B, _ = rates.shape
        pop = rates.view(n, B, self.act_dim, self.decoder_pop_dim)
        weight, bias = pick(self.decoder_weight, member), pick(self.decoder_bias, member)
        mu = (pop * weight.unsqueeze(1)).sum(-1) + bias.unsqueeze(1)
        return mu, self.log_std_net(obs, member, self._use_compiled())

    def mean_path_parameters(self) -> list[nn.Parameter]:
        return [self.encoder_mean, self.encoder_std, *self.snn.parameters(), self.decoder_weight, self.decoder_bias]

    def log_std_parameters(self) -> list[nn.Parameter]:
        return list(self.log_std_net.parameters())

    # -- the published layout (PopSAN's state-dict names) of one member
    def published_names(self) -> dict[str, tuple[Any, tuple[int, ...]]]:
        """Map published parameter name -> (stacked tensor, shape of one member in that layout)."""
        names: dict[str, tuple[Any, tuple[int, ...]]] = {
            "encoder.mean": (self.encoder_mean, (1, *self.encoder_mean.shape[1:])),
            "encoder.std": (self.encoder_std, (1, *self.encoder_std.shape[1:])),
        }
        for i, layer in enumerate(self.snn_layers):
            key = "snn.out" if i == len(self.snn) - 1 else f"snn.hidden{i}"
            names[f"{key}.weight"] = (layer.weight, tuple(layer.weight.shape[1:]))
            names[f"{key}.bias"] = (layer.bias, tuple(layer.bias.shape[1:]))
        names["decoder.weight"] = (self.decoder_weight, (self.act_dim, 1, self.decoder_pop_dim))
        names["decoder.bias"] = (self.decoder_bias, (self.act_dim,))
        for i, layer in enumerate(self.log_std_net.linear_layers):
            names[f"log_std.layer{i}.weight"] = (layer.weight, tuple(layer.weight.shape[1:]))
            names[f"log_std.layer{i}.bias"] = (layer.bias, tuple(layer.bias.shape[1:]))
        return names

    @torch.no_grad()
    def load_published(self, member: int, params: dict[str, Tensor]) -> None:
        """Copy one agent's parameters, given in the published layout, into member ``member``."""
        names = self.published_names()
        missing = sorted(set(names) - set(params))
        if missing:
            raise KeyError(f"missing parameters: {', '.join(missing)}")
        for name, (stacked, shape) in names.items():
            value = torch.as_tensor(params[name])
            if tuple(value.shape) != shape:
                raise ValueError(f"parameter {name} has shape {tuple(value.shape)}, expected {shape}")
            stacked[member].copy_(value.reshape(stacked.shape[1:]))

    def published_grad(self, member: int, name: str) -> Tensor:
        """Gradient of one member's parameter, reshaped to the published layout."""
        stacked, shape = self.published_names()[name]
        assert stacked.grad is not None, f"no gradient for {name}"
        return stacked.grad[member].reshape(shape)


class MLPActor(Actor):
    """The plain SAC squashed-Gaussian actor: shared trunk, linear mu and log-std heads."""

    def __init__(
        self,
        members: int,
        obs_dim: int,
        act_dim: int,
        act_limit: float = 1.0,
        hidden_sizes: Sequence[int] = (256, 256),
        activation: str = "relu",
        compiled: bool = False,
    ) -> None:
        super().__init__()
        self.members, self.compiled = members, compiled
        self.set_act_limit(act_limit)
        self.trunk = StackedMLP(members, [obs_dim, *hidden_sizes], activation, final_activation=True)
        self.mu_head = StackedLinear(members, hidden_sizes[-1], act_dim)
        self.log_std_head = StackedLinear(members, hidden_sizes[-1], act_dim)
        self.last_firing_rates: list[Tensor] = []

    def mean_and_log_std(self, obs: Tensor, member: int | None = None) -> tuple[Tensor, Tensor]:
        h = self.trunk(obs, member, self._use_compiled())
        return self.mu_head(h, member), self.log_std_head(h, member)

    def mean_path_parameters(self) -> list[nn.Parameter]:
        return [*self.trunk.parameters(), *self.mu_head.parameters()]

    def log_std_parameters(self) -> list[nn.Parameter]:
        return list(self.log_std_head.parameters())


class CriticEnsemble(nn.Module):
    """m critics Q_j(s, a) -> c heads (one per quantile level), evaluated as one stacked MLP."""

    def __init__(
        self,
        members: int,
        obs_dim: int,
        act_dim: int,
        hidden_sizes: Sequence[int],
        n_heads: int,
        activation: str,
        compiled: bool = False,
    ) -> None:
        super().__init__()
        self.members = members
        # compiled in every pass: critics are evaluated by the update only, at its fixed shapes
        self.net = StackedMLP(members, [obs_dim + act_dim, *hidden_sizes, n_heads], activation, compiled=compiled)

    def forward(self, obs: Tensor, act: Tensor, frozen: bool = False) -> Tensor:
        """obs [M, obs_dim], act [M, act_dim] -> heads [members, M, c].

        ``frozen`` evaluates the critics as constants, for the actors' loss: the backward then
        computes no critic weight gradients at all.
        """
        x = torch.cat([obs, act], dim=-1)
        return self.net(x.expand(self.members, *x.shape), frozen=frozen)
