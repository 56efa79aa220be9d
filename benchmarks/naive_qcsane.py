"""The baseline: the QC_SANE update structured like the published code.

One ``nn.Module`` per agent, the spiking network evaluated one time step at a time
through every layer, one critic module at a time, one Adam per agent, a Python loop for
the Polyak update. It computes the same function as :meth:`qcsane.agent.QCSANE.update`
(``tests/test_naive_equivalence.py`` holds them equal); ``qcsane bench`` times both.
"""

from __future__ import annotations

import itertools

import torch
import torch.nn.functional as F
from torch import nn

from qcsane import losses
from qcsane.networks import LOG_STD_MAX, LOG_STD_MIN
from qcsane.spiking import NEURONS, rect_spike, straight_through_spike

ACT = {"selu": nn.SELU, "relu": nn.ReLU}


def mlp(sizes, activation):
    layers = []
    for j in range(len(sizes) - 1):
        layers += [nn.Linear(sizes[j], sizes[j + 1])]
        if j < len(sizes) - 2:
            layers += [ACT[activation]()]
    return nn.Sequential(*layers)


class PopSANAgent(nn.Module):
    """One published PopSAN actor (encoder, step-by-step spiking MLP, Conv1d decoder, log-std MLP)."""

    def __init__(self, obs_dim, act_dim, pop_in, pop_out, hidden, spike_ts, activation, act_limit):
        super().__init__()
        self.obs_dim, self.act_dim, self.pop_out, self.spike_ts, self.act_limit = (
            obs_dim,
            act_dim,
            pop_out,
            spike_ts,
            act_limit,
        )
        self.mean = nn.Parameter(torch.zeros(1, obs_dim, pop_in))
        self.std = nn.Parameter(torch.zeros(1, obs_dim, pop_in))
        sizes = [obs_dim * pop_in, *hidden, act_dim * pop_out]
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        self.decoder = nn.Conv1d(act_dim, act_dim, pop_out, groups=act_dim)
        self.log_std = mlp([obs_dim, *hidden, act_dim], activation)

    def forward(self, obs, eps):
        B = obs.shape[0]
        act = torch.exp(-0.5 * (obs.view(-1, self.obs_dim, 1) - self.mean).pow(2) / self.std.pow(2)).view(B, -1)
        volt = torch.zeros_like(act)
        in_spikes = []
        for _ in range(self.spike_ts):
            volt = volt + act
            s = straight_through_spike(volt)
            in_spikes.append(s)
            volt = volt - s * NEURONS.encoder_threshold
        states = [[obs.new_zeros(B, layer.out_features) for _ in range(3)] for layer in self.layers]
        out = obs.new_zeros(B, self.layers[-1].out_features)
        for t in range(self.spike_ts):
            x = in_spikes[t]
            for i, layer in enumerate(self.layers):
                cur, v, s = states[i]
                cur = cur * NEURONS.current_decay + layer(x)
                v = v * NEURONS.voltage_decay * (1.0 - s) + cur
                s = rect_spike(v)
                states[i] = [cur, v, s]
                x = s
            out = out + x
        out = out / self.spike_ts
        mu = self.decoder(out.view(-1, self.act_dim, self.pop_out)).view(-1, self.act_dim)
        log_std = torch.clamp(self.log_std(obs), LOG_STD_MIN, LOG_STD_MAX)
        std = torch.exp(log_std)
        dist = torch.distributions.Normal(mu, std)
        u = mu + std * eps
        logp = dist.log_prob(u).sum(-1) - (2 * (torch.log(torch.tensor(2.0)) - u - F.softplus(-2 * u))).sum(-1)
        return self.act_limit * torch.tanh(u), logp

    def param_groups(self, actor_lr, log_std_lr):
        mean_path = [self.mean, self.std, *self.layers.parameters(), *self.decoder.parameters()]
        return [{"params": mean_path, "lr": actor_lr}, {"params": list(self.log_std.parameters()), "lr": log_std_lr}]


class NaiveQCSANE:
    """The published update loop over separate agent and critic modules."""

    def __init__(self, fast):
        c, s = fast.config, fast.spec
        self.config, self.selected, self.kappa = c, fast.selected, fast.kappa
        limit = fast.actor.act_limit
        self.agents = [
            PopSANAgent(
                s.obs_dim,
                s.act_dim,
                c.encoder_pop_dim,
                c.decoder_pop_dim,
                c.hidden_sizes,
                c.spike_ts,
                c.activation,
                limit,
            )
            for _ in range(c.n_agents)
        ]
        sizes = [s.obs_dim + s.act_dim, *c.hidden_sizes, c.n_heads]
        self.critics = [mlp(sizes, c.activation) for _ in range(c.n_critics)]
        self.targets = [mlp(sizes, c.activation) for _ in range(c.n_critics)]
        self.copy_from(fast)
        for q in self.targets:
            q.requires_grad_(False)
        self.pi_opts = [torch.optim.Adam(a.param_groups(c.actor_lr, c.log_std_lr), foreach=False) for a in self.agents]
        self.q_params = list(itertools.chain(*(q.parameters() for q in self.critics)))
        self.q_opt = torch.optim.Adam(self.q_params, lr=c.critic_lr, foreach=False)

    @torch.no_grad()
    def copy_from(self, fast):
        """Take every weight from a :class:`QCSANE` agent (stacked layout -> per-module layout)."""
        for i, agent in enumerate(self.agents):
            names = fast.actor.published_names()
            agent.mean.copy_(names["encoder.mean"][0][i].unsqueeze(0))
            agent.std.copy_(names["encoder.std"][0][i].unsqueeze(0))
            for j, layer in enumerate(agent.layers):
                layer.weight.copy_(fast.actor.snn[j].weight[i])
                layer.bias.copy_(fast.actor.snn[j].bias[i])
            agent.decoder.weight.copy_(fast.actor.decoder_weight[i].unsqueeze(1))
            agent.decoder.bias.copy_(fast.actor.decoder_bias[i])
            for j, layer in enumerate(agent.log_std[::2]):
                layer.weight.copy_(fast.actor.log_std_net.layers[j].weight[i])
                layer.bias.copy_(fast.actor.log_std_net.layers[j].bias[i])
        for stack, nets in ((fast.critic, self.critics), (fast.critic_target, self.targets)):
            for j, net in enumerate(nets):
                for k, layer in enumerate(net[::2]):
                    layer.weight.copy_(stack.net.layers[k].weight[j])
                    layer.bias.copy_(stack.net.layers[k].bias[j])
        for module in (*self.agents, *self.critics, *self.targets):
            module.to(fast.dtype)

    def update(self, b, noise):
        c = self.config
        obs, act, rew, next_obs, done = b["obs"], b["act"], b["rew"], b["next_obs"], b["done"]
        with torch.no_grad():
            a2, logp2 = self.agents[self.selected](next_obs, noise["next"][0])
            heads = torch.stack([q(torch.cat([next_obs, a2], -1)) for q in self.targets])
            y = losses.critic_target(heads, rew, done, logp2, c.gamma, c.alpha, c.critic_loss, c.drop_per_net)
        loss_q = 0.0
        for q in self.critics:
            loss_q = loss_q + losses.critic_loss(
                q(torch.cat([obs, act], -1)).unsqueeze(0), y, c.critic_loss, self.kappa
            )
        self.q_opt.zero_grad()
        loss_q.backward()
        self.q_opt.step()
        for p in self.q_params:
            p.requires_grad_(False)
        for i, agent in enumerate(self.agents):
            a, logp = agent(obs, noise["pi"][i])
            heads = torch.stack([q(torch.cat([obs, a], -1)) for q in self.critics])
            loss_pi = losses.actor_loss(
                losses.actor_values(heads, c.critic_loss).unsqueeze(0), logp.unsqueeze(0), c.alpha
            )
            self.pi_opts[i].zero_grad()
            loss_pi.backward()
            self.pi_opts[i].step()
        for p in self.q_params:
            p.requires_grad_(True)
        with torch.no_grad():
            for q, q_targ in zip(self.critics, self.targets):
                for p, p_targ in zip(q.parameters(), q_targ.parameters()):
                    p_targ.mul_(1 - c.tau)
                    p_targ.add_(c.tau * p)
