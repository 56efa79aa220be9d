"""The actor ensembles: PopSAN (spiking mean path, MLP log-std) and SAC's MLP Gaussian actor.

Both take observations [members, B, obs_dim] and return the squashed-Gaussian action of
every agent (:func:`qcsane.functional.squashed_gaussian`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import cast

import torch
from torch import Tensor, nn

from qcsane.fast.mode import Executes
from qcsane.fast.numpy_policy import MLPArrays, NumpyPolicy, SpikingArrays
from qcsane.fast.spiking import autograd_mean_path, fused, layerwise_mean_path
from qcsane.functional import squashed_gaussian
from qcsane.neurons import NEURONS, Neuron, population_decode
from qcsane.nn.stacked import Layout, Member, Stacked, StackedLinear, StackedMLP, pick


class Actor(Stacked, Executes):
    """Common interface of the actor ensembles: the mean path, the log-std path and sampling.

    Its ``mode`` says how it executes (set from above: :func:`qcsane.accelerate.execution`).
    """

    act_limit: float | Tensor
    activation: str
    spike_counts: Tensor | None
    """The last pass's spikes of each member and population [members, populations] (None: no spikes)."""
    spike_slots: list[int]
    """Per population, the spikes a member's last pass could have made (time steps x batch x neurons)."""

    @property
    def population_rates(self) -> Tensor | None:
        """The last pass's firing rates [members, populations]: spikes per neuron per time step over its batch."""
        if self.spike_counts is None:
            return None
        return self.spike_counts / torch.tensor(
            self.spike_slots, dtype=self.spike_counts.dtype, device=self.spike_counts.device
        )

    def set_act_limit(self, act_limit: float | Tensor) -> None:
        """A scalar bound, or one per action dimension (kept as a buffer so it follows .to())."""
        if isinstance(act_limit, Tensor):
            self.register_buffer("act_limit", act_limit.clone().float())
        else:
            self.act_limit = float(act_limit)

    def mean_and_log_std(self, obs: Tensor, member: Member = None) -> tuple[Tensor, Tensor]:
        raise NotImplementedError

    def forward(
        self,
        obs: Tensor,
        eps: Tensor | None = None,
        deterministic: bool = False,
        with_logprob: bool = True,
        member: Member = None,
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

    def numpy_policy(self, member: int) -> NumpyPolicy:
        """Member ``member`` as a NumPy policy on zero-copy views of the (CPU) parameters."""
        if any(p.device.type != "cpu" for p in self.parameters()):
            raise ValueError("a NumPy policy needs CPU parameters")
        limit = self.act_limit
        return NumpyPolicy(
            self._member_arrays(member),
            self.activation,
            limit.numpy() if isinstance(limit, Tensor) else float(limit),
        )

    def _member_arrays(self, member: int) -> SpikingArrays | MLPArrays:
        raise NotImplementedError


def _view(p: Tensor, member: int):
    return p.detach()[member].numpy()  # zero-copy


def _layers(layers: Iterable[nn.Module], member: int) -> list[tuple]:
    return [
        (_view(cast(StackedLinear, lay).weight, member), _view(cast(StackedLinear, lay).bias, member)) for lay in layers
    ]


class SpikingActor(Actor):
    """PopSAN: population encoder -> LIF spiking MLP -> population decoder (mu); MLP log-std.

    Evaluated layer by layer (:mod:`qcsane.fast.spiking`): the function of the published
    time-step-by-time-step order (:class:`qcsane.reference.PopSANAgent`). ``neurons`` is the
    neuron model of the hidden and output populations (:mod:`qcsane.neurons`).
    """

    neurons: Neuron

    def __init__(
        self,
        members: int,
        obs_dim: int,
        act_dim: int,
        act_limit: float | Tensor = 1.0,
        encoder_pop_dim: int = 10,
        decoder_pop_dim: int = 10,
        hidden_sizes: Sequence[int] = (256, 256),
        spike_ts: int = 5,
        mean_range: tuple[float, float] = (-3.0, 3.0),
        encoder_std: float = math.sqrt(0.15),
        activation: str = "selu",
        neurons: Neuron = NEURONS,
        rate_grad: bool = False,
    ) -> None:
        super().__init__()
        self.members, self.obs_dim, self.act_dim = members, obs_dim, act_dim
        self.rate_grad = rate_grad
        """Whether the populations' rates carry gradient (a firing penalty trains on them)."""
        self.set_act_limit(act_limit)
        self.decoder_pop_dim, self.spike_ts, self.neurons = decoder_pop_dim, spike_ts, neurons
        self.activation = activation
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
        self.spike_counts: Tensor | None = None  # populations: encoder, hidden layers, output
        self.spike_slots: list[int] = []

    @property
    def snn_layers(self) -> list[StackedLinear]:
        """The spiking network's synapses, input to output population."""
        return [cast(StackedLinear, layer) for layer in self.snn]

    def _receptive_fields(self, member: Member) -> tuple[Tensor, Tensor]:
        return pick(self.encoder_mean, member), pick(self.encoder_std, member)

    def output_rates(self, obs: Tensor, member: Member = None) -> Tensor:
        """Firing rates [members, B, act_dim * pop] of the output population."""
        layers = [(pick(layer.weight, member), pick(layer.bias, member)) for layer in self.snn_layers]
        mean, std = self._receptive_fields(member)
        c, mode = self.neurons, self.mode.active()
        if fused(c):  # the one switch between the fused LIF and any neuron model on autograd
            out, self.spike_counts = layerwise_mean_path(obs, mean, std, layers, self.spike_ts, c, mode, self.rate_grad)
        else:
            out, self.spike_counts = autograd_mean_path(obs, mean, std, layers, self.spike_ts, c, mode, self.rate_grad)
        slots = self.spike_ts * obs.shape[1]
        self.spike_slots = [slots * n for n in (mean.shape[1] * mean.shape[2], *(b.shape[-1] for _, b in layers))]
        return out

    def mean_and_log_std(self, obs: Tensor, member: Member = None) -> tuple[Tensor, Tensor]:
        rates = self.output_rates(obs, member)
        n, B, _ = rates.shape
        pop = rates.view(n, B, self.act_dim, self.decoder_pop_dim)
        weight, bias = pick(self.decoder_weight, member), pick(self.decoder_bias, member)
        mu = population_decode(pop, weight.unsqueeze(1), bias.unsqueeze(1))
        return mu, self.log_std_net(obs, member)

    def mean_path_parameters(self) -> list[nn.Parameter]:
        return [self.encoder_mean, self.encoder_std, *self.snn.parameters(), self.decoder_weight, self.decoder_bias]

    def log_std_parameters(self) -> list[nn.Parameter]:
        return list(self.log_std_net.parameters())

    def layout(self) -> Layout:
        """PopSAN's state-dict names and shapes of one agent."""
        names: Layout = {
            "encoder.mean": (self.encoder_mean, (1, *self.encoder_mean.shape[1:])),
            "encoder.std": (self.encoder_std, (1, *self.encoder_std.shape[1:])),
        }
        for i, layer in enumerate(self.snn_layers):
            names.update(layer.layout("snn.out" if i == len(self.snn) - 1 else f"snn.hidden{i}"))
        names["decoder.weight"] = (self.decoder_weight, (self.act_dim, 1, self.decoder_pop_dim))
        names["decoder.bias"] = (self.decoder_bias, (self.act_dim,))
        names.update(self.log_std_net.layout("log_std"))
        return names

    def _member_arrays(self, member: int) -> SpikingArrays:
        return SpikingArrays(
            _view(self.encoder_mean, member),
            _view(self.encoder_std, member),
            _layers(self.snn, member),
            _view(self.decoder_weight, member),
            _view(self.decoder_bias, member),
            _layers(self.log_std_net.layers, member),
            self.spike_ts,
            self.neurons,
        )


class MLPActor(Actor):
    """The plain SAC squashed-Gaussian actor: shared trunk, linear mu and log-std heads."""

    def __init__(
        self,
        members: int,
        obs_dim: int,
        act_dim: int,
        act_limit: float | Tensor = 1.0,
        hidden_sizes: Sequence[int] = (256, 256),
        activation: str = "relu",
    ) -> None:
        super().__init__()
        self.members, self.activation = members, activation
        self.set_act_limit(act_limit)
        self.trunk = StackedMLP(members, [obs_dim, *hidden_sizes], activation, final_activation=True)
        self.mu_head = StackedLinear(members, hidden_sizes[-1], act_dim)
        self.log_std_head = StackedLinear(members, hidden_sizes[-1], act_dim)
        self.spike_counts: Tensor | None = None  # no spikes
        self.spike_slots: list[int] = []

    def mean_and_log_std(self, obs: Tensor, member: Member = None) -> tuple[Tensor, Tensor]:
        h = self.trunk(obs, member)
        return self.mu_head(h, member), self.log_std_head(h, member)

    def mean_path_parameters(self) -> list[nn.Parameter]:
        return [*self.trunk.parameters(), *self.mu_head.parameters()]

    def log_std_parameters(self) -> list[nn.Parameter]:
        return list(self.log_std_head.parameters())

    def layout(self) -> Layout:
        """SAC's actor of one agent: ``trunk.layer{i}``, ``mu``, ``log_std`` (weight, bias)."""
        return {**self.trunk.layout("trunk"), **self.mu_head.layout("mu"), **self.log_std_head.layout("log_std")}

    def _member_arrays(self, member: int) -> MLPArrays:
        return MLPArrays(
            _layers(self.trunk.layers, member),
            (_view(self.mu_head.weight, member), _view(self.mu_head.bias, member)),
            (_view(self.log_std_head.weight, member), _view(self.log_std_head.bias, member)),
        )
