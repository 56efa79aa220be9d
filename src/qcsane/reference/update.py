"""The reference networks and update: the published structure, written plainly.

One ``nn.Module`` per agent, the spiking network evaluated one time step at a time
through every layer, one critic at a time, one Adam per agent, a Python Polyak loop;
eq. (2)-(3) and Algorithm 1's update in a few dozen lines. Every formula is written out
here again, on purpose, independently of the rest of the package (neurons, surrogate
gradients, losses): a bug in the shared definitions then shows as a difference.

Parameter names are the published ones (``encoder.mean``, ``snn.hidden0.weight``,
``decoder.weight``, ``log_std.layer0.weight``; critics ``layer0.weight``), which is the
per-member layout of the stacked networks, so weights move between the two as plain
state dicts (:meth:`ReferenceQCSANE.load_published`).
"""

from __future__ import annotations

import itertools
import math
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# PopSAN's neurons (published constants)
CURRENT_DECAY, VOLTAGE_DECAY, THRESHOLD, SURROGATE_WINDOW, ENCODER_THRESHOLD = 0.5, 0.75, 0.5, 0.5, 0.999
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
ACTIVATIONS = {"selu": F.selu, "relu": F.relu}


class PseudoEncoderSpike(torch.autograd.Function):
    """Encoder spike H(v - 0.999) whose gradient passes straight through."""

    @staticmethod
    def forward(ctx, volt: Tensor) -> Tensor:  # type: ignore[override]
        return volt.gt(ENCODER_THRESHOLD).type_as(volt)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        return grad.clone()


class PseudoSpikeRect(torch.autograd.Function):
    """LIF spike H(v - 0.5) with the rectangular surrogate gradient 1[|v - 0.5| < 0.5]."""

    @staticmethod
    def forward(ctx, volt: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(volt)
        return volt.gt(THRESHOLD).type_as(volt)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        (volt,) = ctx.saved_tensors
        return grad * (abs(volt - THRESHOLD) < SURROGATE_WINDOW).type_as(grad)


def mlp(sizes: list[int]) -> nn.ModuleDict:
    """Linear layers named layer0, layer1, ...; applied by :func:`run_mlp`."""
    return nn.ModuleDict({f"layer{j}": nn.Linear(i, o) for j, (i, o) in enumerate(zip(sizes[:-1], sizes[1:]))})


def run_mlp(layers: nn.ModuleDict, x: Tensor, activation: str, final_activation: bool = False) -> Tensor:
    for j, layer in enumerate(layers.values()):
        x = layer(x)
        if j < len(layers) - 1 or final_activation:
            x = ACTIVATIONS[activation](x)
    return x


def squash(mu: Tensor, log_std: Tensor, eps: Tensor | None, act_limit: Any) -> tuple[Tensor, Tensor]:
    """a = act_limit tanh(u), u = mu + std eps (u = mu when eps is None), with the tanh-corrected log-prob."""
    std = torch.exp(torch.clamp(log_std, LOG_STD_MIN, LOG_STD_MAX))
    u = mu if eps is None else mu + std * eps
    logp = torch.distributions.Normal(mu, std).log_prob(u).sum(-1)
    logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
    return act_limit * torch.tanh(u), logp


class Encoder(nn.Module):
    """Learnable Gaussian receptive fields: pop neurons per observation dimension, means evenly over mean_range."""

    def __init__(self, obs_dim: int, pop: int, mean_range: tuple[float, float], std: float) -> None:
        super().__init__()
        low, high = mean_range
        means = torch.tensor([low + (high - low) * k / (pop - 1) for k in range(pop)] if pop > 1 else [low])
        self.mean = nn.Parameter(means.repeat(obs_dim, 1).unsqueeze(0))
        self.std = nn.Parameter(torch.full((1, obs_dim, pop), float(std)))


class PopSANAgent(nn.Module):
    """One published PopSAN actor: Gaussian receptive fields, regular spikes, LIF MLP, Conv1d decoder."""

    def __init__(self, obs_dim: int, act_dim: int, config: Any, act_limit: Any) -> None:
        super().__init__()
        self.obs_dim, self.act_dim, self.act_limit = obs_dim, act_dim, act_limit
        self.pop_out, self.spike_ts, self.activation = config.decoder_pop_dim, config.spike_ts, config.activation
        self.encoder = Encoder(obs_dim, config.encoder_pop_dim, config.mean_range, config.encoder_std)
        sizes = [obs_dim * config.encoder_pop_dim, *config.hidden_sizes, act_dim * config.decoder_pop_dim]
        names = [f"hidden{i}" for i in range(len(sizes) - 2)] + ["out"]
        self.snn = nn.ModuleDict({n: nn.Linear(i, o) for n, i, o in zip(names, sizes[:-1], sizes[1:])})
        self.decoder = nn.Conv1d(act_dim, act_dim, config.decoder_pop_dim, groups=act_dim)
        self.log_std = mlp([obs_dim, *config.hidden_sizes, act_dim])

    def encode(self, obs: Tensor) -> list[Tensor]:
        """Encoder spikes of every time step, each [B, obs_dim * pop]."""
        B = obs.shape[0]
        field = obs.view(B, self.obs_dim, 1) - self.encoder.mean
        act = torch.exp(-0.5 * field.pow(2) / self.encoder.std.pow(2)).view(B, -1)
        volt, spikes = torch.zeros_like(act), []
        for _ in range(self.spike_ts):
            volt = volt + act
            spike = PseudoEncoderSpike.apply(volt)
            volt = volt - spike * ENCODER_THRESHOLD
            spikes.append(spike)
        return spikes

    def output_rates(self, obs: Tensor) -> Tensor:
        """Firing rate of the output population over spike_ts steps, time step by time step."""
        spikes, B = self.encode(obs), obs.shape[0]
        layers = [cast(nn.Linear, layer) for layer in self.snn.values()]
        cur = [torch.zeros(B, lay.out_features).type_as(obs) for lay in layers]
        volt, spike = [c.clone() for c in cur], [c.clone() for c in cur]
        counts = [c.clone() for c in cur]  # every layer's spikes, summed over time (its last: the output's)
        for t in range(self.spike_ts):
            x = spikes[t]
            for i, layer in enumerate(layers):
                cur[i] = cur[i] * CURRENT_DECAY + layer(x)
                volt[i] = volt[i] * VOLTAGE_DECAY * (1.0 - spike[i]) + cur[i]
                spike[i] = PseudoSpikeRect.apply(volt[i])
                x = spike[i]
                counts[i] = counts[i] + x
        # spikes per neuron per time step of every population over the batch, with gradient (a firing penalty's)
        self.population_rates = torch.stack([torch.stack(spikes).mean(), *(n.mean() / self.spike_ts for n in counts)])
        return counts[-1] / self.spike_ts

    def mean_and_log_std(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        rates = self.output_rates(obs).view(-1, self.act_dim, self.pop_out)
        return self.decoder(rates).view(-1, self.act_dim), run_mlp(self.log_std, obs, self.activation)

    def forward(self, obs: Tensor, eps: Tensor | None) -> tuple[Tensor, Tensor]:
        return squash(*self.mean_and_log_std(obs), eps, self.act_limit)


class MLPAgent(nn.Module):
    """SAC's squashed-Gaussian MLP actor: trunk, linear mu and log-std heads."""

    def __init__(self, obs_dim: int, act_dim: int, config: Any, act_limit: Any) -> None:
        super().__init__()
        self.activation, self.act_limit = config.activation, act_limit
        self.trunk = mlp([obs_dim, *config.hidden_sizes])
        self.mu = nn.Linear(config.hidden_sizes[-1], act_dim)
        self.log_std = nn.Linear(config.hidden_sizes[-1], act_dim)

    def forward(self, obs: Tensor, eps: Tensor | None) -> tuple[Tensor, Tensor]:
        h = run_mlp(self.trunk, obs, self.activation, final_activation=True)
        return squash(self.mu(h), self.log_std(h), eps, self.act_limit)


class Critic(nn.Module):
    """Q(s, a) -> c heads (one per quantile level) from one shared MLP."""

    def __init__(self, obs_dim: int, act_dim: int, config: Any, n_heads: int) -> None:
        super().__init__()
        self.activation = config.activation
        self.net = mlp([obs_dim + act_dim, *config.hidden_sizes, n_heads])

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        return run_mlp(self.net, torch.cat([obs, act], -1), self.activation)


class ReferenceQCSANE:
    """QC_SANE's agents and critics as separate modules, with the update of Algorithm 1.

    Built with its own initial weights (the published initialisation, from torch's global
    generator); :meth:`load_published` copies in another model's (e.g. the fast path's, for
    the equality tests).
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        act_limit: Any,
        config: Any,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
    ) -> None:
        c = self.config = config
        self.obs_dim, self.act_dim, self.selected = obs_dim, act_dim, 0
        if isinstance(act_limit, Tensor):
            act_limit = act_limit.to(device, dtype)
        agent_cls: type[PopSANAgent | MLPAgent] = PopSANAgent if c.actor == "spiking" else MLPAgent
        self.agents = [agent_cls(obs_dim, act_dim, c, act_limit).to(device, dtype) for _ in range(c.n_agents)]
        self.critics = [Critic(obs_dim, act_dim, c, self.n_heads).to(device, dtype) for _ in range(c.n_critics)]
        self.targets = [Critic(obs_dim, act_dim, c, self.n_heads).to(device, dtype) for _ in range(c.n_critics)]
        for q, q_targ in zip(self.critics, self.targets):
            q_targ.load_state_dict(q.state_dict())
            q_targ.requires_grad_(False)
        self.kappa = torch.tensor(c.quantiles, dtype=dtype, device=device)
        self.target_entropy = c.target_entropy_per_dim * act_dim  # -dim(A) by default
        self.log_alpha: Tensor | None = None  # SAC's automatic entropy tuning, when alpha_auto
        if c.alpha_auto:
            self.log_alpha = torch.tensor(math.log(c.alpha), dtype=dtype, device=device, requires_grad=True)
        self._build_optimizers()

    @property
    def n_heads(self) -> int:
        c = self.config
        return 1 if c.critic_loss == "mse" else c.tqc_quantiles if c.critic_loss == "tqc" else len(c.quantiles)

    def _build_optimizers(self) -> None:
        c = self.config
        self.pi_opts = [torch.optim.Adam(self.param_groups(a), foreach=False) for a in self.agents]
        self.q_params = list(itertools.chain(*(q.parameters() for q in self.critics)))
        self.q_opt = torch.optim.Adam(self.q_params, lr=c.critic_lr, foreach=False)
        if self.log_alpha is not None:
            self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=c.alpha_lr, foreach=False)

    def load_published(
        self,
        agents: list[dict[str, Tensor]],
        critics: list[dict[str, Tensor]],
        targets: list[dict[str, Tensor]],
        log_alpha: float | None = None,
    ) -> ReferenceQCSANE:
        """Copy in weights given in the published layout (one state dict per agent, critic, target critic)."""
        for agent, state in zip(self.agents, agents, strict=True):
            agent.load_state_dict(state)
        for nets, states in ((self.critics, critics), (self.targets, targets)):
            for q, state in zip(nets, states, strict=True):
                q.net.load_state_dict(state)
        if log_alpha is not None and self.log_alpha is not None:
            with torch.no_grad():
                self.log_alpha.fill_(log_alpha)
        self._build_optimizers()
        return self

    @torch.no_grad()
    def act(self, obs: Tensor, agent: int, deterministic: bool) -> Tensor:
        """Agent ``agent``'s action for normalised observations [B, obs]: act_limit tanh(mu + std eps) or tanh(mu)."""
        eps = None if deterministic else torch.randn(obs.shape[0], self.act_dim, dtype=obs.dtype).to(obs.device)
        return self.agents[agent](obs, eps)[0]

    def param_groups(self, agent: PopSANAgent | MLPAgent) -> list[dict[str, Any]]:
        """The mean path at actor_lr, the log-std path at log_std_lr."""
        log_std = list(agent.log_std.parameters())
        mean_path = [p for p in agent.parameters() if all(p is not q for q in log_std)]
        return [{"params": mean_path, "lr": self.config.actor_lr}, {"params": log_std, "lr": self.config.log_std_lr}]

    # ---- eq. (2)-(3) and the alternatives, written out
    def target(self, next_heads: list[Tensor], rew: Tensor, done: Tensor, next_logp: Tensor, alpha: float) -> Tensor:
        c = self.config
        if c.critic_loss == "tqc":  # pool every critic's atoms, drop the top drop_per_net per critic
            atoms = torch.cat(next_heads, -1).sort(-1).values
            atoms = atoms[:, : len(next_heads) * (c.n_heads - c.drop_per_net)]
            return rew[:, None] + c.gamma * (1 - done[:, None]) * (atoms - alpha * next_logp[:, None])
        q_next = torch.min(torch.stack([h.mean(-1) for h in next_heads]), 0).values  # min_j mean_k Qbar_j^k
        return rew + c.gamma * (1 - done) * (q_next - alpha * next_logp)

    def critic_loss(self, heads: Tensor, y: Tensor) -> Tensor:
        """One critic's loss, averaged over the batch; heads [B, c]."""
        loss, kappa = self.config.critic_loss, self.kappa
        if loss == "mse":
            return ((heads[:, 0] - y) ** 2).mean()
        if loss == "quantile":  # eq. (2): every level's pinball term on the residual of the mean head
            delta = (y - heads.mean(-1))[:, None]
            return torch.max(kappa * delta, (kappa - 1) * delta).sum(-1).mean()
        if loss == "quantile_per_head":
            delta = y[:, None] - heads
            return torch.max(kappa * delta, (kappa - 1) * delta).sum(-1).mean()
        n = heads.shape[-1]  # tqc: quantile Huber loss of every head against every kept atom
        tau = (torch.arange(n, device=heads.device, dtype=heads.dtype) + 0.5) / n
        delta = y[:, None, :] - heads[:, :, None]
        huber = torch.where(delta.abs() > 1, delta.abs() - 0.5, 0.5 * delta**2)
        return ((tau[None, :, None] - (delta.detach() < 0).type_as(delta)).abs() * huber).mean()

    def actor_value(self, heads: list[Tensor]) -> Tensor:
        if self.config.critic_loss == "tqc":
            return torch.stack([h.mean(-1) for h in heads]).mean(0)
        return torch.min(torch.stack([h.mean(-1) for h in heads]), 0).values

    def firing_penalty(self, rates: Tensor) -> Tensor:
        """Sparse firing (beyond the paper): lambda x (rates above the target, or SOPs per MLP MAC above it)."""
        c, obs, act = self.config, self.obs_dim, self.act_dim
        if c.firing_penalty == "rate":
            return c.firing_weight * torch.clamp(rates - c.firing_target, min=0).mean()
        neurons = [obs * c.encoder_pop_dim, *c.hidden_sizes, act * c.decoder_pop_dim]
        synapses = [*c.hidden_sizes, act * c.decoder_pop_dim, 1]  # per neuron; an output neuron's: its decoder weight
        mlp = [obs, *c.hidden_sizes, act]
        macs = sum(i * o for i, o in zip(mlp[:-1], mlp[1:]))
        sops = sum(c.spike_ts * k * f * r for k, f, r in zip(neurons, synapses, rates))
        return c.firing_weight * torch.clamp(sops / macs - c.firing_target, min=0)

    # ---- Algorithm 1's update
    def update(self, b: dict[str, Tensor], noise: dict[str, Tensor]) -> dict[str, Tensor]:
        c = self.config
        obs, act, rew, next_obs, done = b["obs"], b["act"], b["rew"], b["next_obs"], b["done"]
        alpha = c.alpha if self.log_alpha is None else math.exp(self.log_alpha.item())
        with torch.no_grad():
            a2, logp2 = self.agents[self.selected](next_obs, noise["next"][0])
            y = self.target([q(next_obs, a2) for q in self.targets], rew, done, logp2, alpha)
        heads = [q(obs, act) for q in self.critics]
        loss_q = sum(self.critic_loss(h, y) for h in heads)
        self.q_opt.zero_grad()
        loss_q.backward()  # type: ignore[union-attr]
        self.q_opt.step()
        for p in self.q_params:
            p.requires_grad_(False)
        losses_pi, logps = [], []
        for i, agent in enumerate(self.agents):
            a, logp = agent(obs, noise["pi"][i])
            loss_pi = (alpha * logp - self.actor_value([q(obs, a) for q in self.critics])).mean()
            losses_pi.append(loss_pi.detach())
            if c.firing_penalty != "off":
                loss_pi = loss_pi + self.firing_penalty(cast(Tensor, agent.population_rates))
            self.pi_opts[i].zero_grad()
            loss_pi.backward()
            self.pi_opts[i].step()
            logps.append(logp.detach())
        for p in self.q_params:
            p.requires_grad_(True)
        if self.log_alpha is not None:  # one alpha for the ensemble: d/d log(alpha) = entropy - target
            loss_alpha = -(self.log_alpha * (torch.cat(logps) + self.target_entropy)).mean()
            self.alpha_opt.zero_grad()
            loss_alpha.backward()
            self.alpha_opt.step()
        with torch.no_grad():
            for q, q_targ in zip(self.critics, self.targets):
                for p, p_targ in zip(q.parameters(), q_targ.parameters()):
                    p_targ.mul_(1 - c.tau)
                    p_targ.add_(c.tau * p)
        return {
            "loss_q": torch.as_tensor(loss_q).detach(),
            "loss_pi": torch.stack(losses_pi).mean(),
            "q": torch.stack([h.detach() for h in heads]).mean(),
            "logp": torch.stack(logps).mean(),
        }
