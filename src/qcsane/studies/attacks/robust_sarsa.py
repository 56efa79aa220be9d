"""Robust Sarsa (Zhang et al., NeurIPS 2020): the attacked policy's own action value, learned, then attacked.

The critic attack lowers the model's *training* critics, which estimate the value of the
stochastic policy that trained them (its entropy bonus included), not of the deterministic
policy being attacked. Robust Sarsa learns Q^pi of the acting policy itself from its own
clean episodes, then attacks that:

* data: ``episodes`` deterministic episodes of the agent (reset seeds of their own stream),
  every step's network input z, the policy's action a = pi(z), the reward and the end;
* fit: n-step Sarsa, Q(z_t, a_t) toward r_t + ... + gamma^(n-1) r_(t+n-1) + gamma^n Q'(z_(t+n), pi(z_(t+n)))
  (no bootstrap past a termination; the last step of a truncated episode has no successor and
  is dropped), Q' a Polyak-averaged copy; n = 50 because one-step TD reaches the start of a
  100-step episode only after ~100 target refreshes; plus the robustness regulariser of SA-PPO's reference code,
  ``reg * mean (Q(z, a~) - Q(z, a))^2`` with a~ the worst action of the l_inf ball of radius
  ``action_eps * act_limit`` around a. The reference bounds that maximum by convex relaxation
  (auto_LiRPA); here ``reg_steps`` projected signed steps approximate it (a lower bound of it).
  The regulariser makes Q smooth around the policy's actions, which is where the attack reads it;
* convergence check: the fit's summary has ``converged`` (the TD loss flat over the last fifth
  of the fit, and Q at the episodes' first steps near the discounted return they obtained) with
  both numbers; an attack on an unconverged Q is still run and reported, and marked;
* attack (method ``sarsa``): -Q_rs(z, pi(z + delta)), maximised by the same projected gradient
  ascent as the critic attack; ``rs`` and ``spsa`` take it as ``objective: sarsa``.

Defaults: SA-PPO's ``--sarsa-eps 0.02 --sarsa-reg 0.1``; its authors advise scanning both and
keeping the strongest attack. Cost: the fit once per grid (``iterations`` minibatch steps,
each ``reg_steps + 2`` forward and backward passes), then ``steps`` passes per action.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from qcsane.envs import EnvLike, EnvSource
from qcsane.errors import StudyError
from qcsane.evaluation import Episode, run_episodes
from qcsane.model import Model
from qcsane.seeds import SeedStream, derive_seed
from qcsane.studies.defaults import ATTACK, STEP_FACTOR

Transitions = dict[str, Tensor]  # z, boot_z [N, obs]; return, discount, start (an episode's first step) [N]


@dataclass(frozen=True)
class SarsaSettings:
    """How robust Sarsa learns the policy's action value."""

    episodes: int = ATTACK["sarsa_episodes"]
    """Clean episodes of the agent whose steps are the training data."""
    iterations: int = ATTACK["sarsa_iterations"]
    """Minibatch steps of the fit."""
    action_eps: float = ATTACK["sarsa_eps"]
    """Radius of the regulariser's action ball, a fraction of the action bound (SA-PPO's --sarsa-eps)."""
    reg: float = ATTACK["sarsa_reg"]
    """Weight of the robustness regulariser (SA-PPO's --sarsa-reg); 0 is plain Sarsa."""
    n_step: int = 50
    """n of n-step Sarsa (1 is TD(0)): value reaches back n steps per target update, not one."""
    tau: float = 0.01
    """Polyak rate of the target network."""
    reg_steps: int = 3
    """Projected steps that search the action ball for the regulariser's maximum."""
    batch_size: int = 256
    """Transitions per minibatch."""
    hidden: int = 256
    """Width of Q's two hidden layers (ReLU)."""
    lr: float = 1e-3
    """Adam's learning rate."""

    def check(self) -> None:
        if self.episodes < 1 or self.iterations < 1 or self.reg_steps < 1:
            raise StudyError("sarsa_episodes, sarsa_iterations and the regulariser's steps must be at least 1")
        if self.action_eps < 0 or self.reg < 0:
            raise StudyError(f"sarsa_eps and sarsa_reg must be at least 0, got {self.action_eps}, {self.reg}")

    def record(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> SarsaSettings:
        """From a study's ``sarsa_episodes``, ``sarsa_iterations``, ``sarsa_eps`` and ``sarsa_reg`` (each optional)."""
        given = {field: kind(params[key]) for field, (key, kind) in PARAMS.items() if params.get(key) is not None}
        settings = cls(**given)
        settings.check()
        return settings


PARAMS: dict[str, tuple[str, type]] = {
    "episodes": ("sarsa_episodes", int),
    "iterations": ("sarsa_iterations", int),
    "action_eps": ("sarsa_eps", float),
    "reg": ("sarsa_reg", float),
}
"""SarsaSettings field -> (the attack study's key, its type)."""

DEFAULT_SARSA = SarsaSettings()


class SarsaQ(nn.Module):
    """Q(z, a): an MLP on the network input and the action."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim + act_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1)
        )

    def forward(self, z: Tensor, action: Tensor) -> Tensor:
        return self.net(torch.cat([z, action], -1).double()).squeeze(-1)  # built in float64 (fit)


Steps = tuple[np.ndarray, np.ndarray, bool]  # one episode: network inputs [L, obs], rewards [L], terminated


def rollout(model: Model, env: EnvLike | EnvSource, agent: int, episodes: int, seed: int) -> list[Steps]:
    """The agent's clean deterministic episodes, each as its inputs, rewards and whether it terminated."""
    steps: dict[int, list[tuple[np.ndarray, float, bool]]] = {}

    def observe(j: int, z: np.ndarray, a: np.ndarray, r: float, terminated: bool, truncated: bool) -> None:
        steps.setdefault(j, []).append((np.array(z, dtype=np.float64), r, terminated))

    runs = [Episode(agent, derive_seed(seed, SeedStream.SARSA_EPISODE, j)) for j in range(episodes)]
    run_episodes(model, env, runs, model.config.max_ep_len, observer=observe)
    return [
        (np.stack([z for z, _, _ in ep]), np.array([r for _, r, _ in ep]), ep[-1][2])
        for ep in (steps[j] for j in sorted(steps))
    ]


def transitions(episodes: list[Steps], gamma: float, n_step: int) -> Transitions:
    """n-step Sarsa's transitions: from step t, the discounted sum of the next m rewards and the input to
    bootstrap from m steps later, m = n_step or what the episode has left; no bootstrap past a termination. A
    truncated episode's last input has no successor: its step is dropped, the steps before bootstrap on it."""
    z, ret, boot, discount, start = [], [], [], [], []
    for inputs, rewards, terminated in episodes:
        length = len(rewards)
        for t in range(length if terminated else length - 1):
            m = min(n_step, length - t if terminated else length - 1 - t)
            z.append(inputs[t])
            ret.append(float(np.sum(gamma ** np.arange(m) * rewards[t : t + m])))
            ends = terminated and t + m == length
            boot.append(inputs[t] if ends else inputs[t + m])
            discount.append(0.0 if ends else gamma**m)
            start.append(t == 0)
    if not z:
        raise StudyError("robust Sarsa needs at least one transition; the agent's episodes were one step long")
    as64 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
    return {
        "z": as64(z),
        "return": as64(ret),
        "boot_z": as64(boot),
        "discount": as64(discount),
        "start": torch.as_tensor(start, dtype=torch.bool),
    }


def fit(
    data: Transitions, policy: Any, act_limit: np.ndarray, settings: SarsaSettings, seed: int
) -> tuple[SarsaQ, dict[str, float]]:
    """Q^pi by robust Sarsa on ``data`` (the policy's actions computed here, by the attacked function itself)."""
    settings.check()
    n = len(data["return"])
    with torch.no_grad():
        a, boot_a = policy(data["z"]).double(), policy(data["boot_z"]).double()
    limit = torch.as_tensor(np.asarray(act_limit, dtype=np.float64)) * settings.action_eps
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        q, target = (SarsaQ(data["z"].shape[1], a.shape[1], settings.hidden).double() for _ in range(2))
    target.load_state_dict(q.state_dict())
    target.requires_grad_(False)
    opt = torch.optim.Adam(q.parameters(), lr=settings.lr)
    gen = torch.Generator().manual_seed(seed)
    td, reg, trace = torch.zeros(()), torch.zeros(()), []
    for _ in range(settings.iterations):
        idx = torch.randint(0, n, (min(settings.batch_size, n),), generator=gen)
        z, act = data["z"][idx], a[idx]
        with torch.no_grad():
            y = data["return"][idx] + data["discount"][idx] * target(data["boot_z"][idx], boot_a[idx])
        td = (q(z, act) - y).pow(2).mean()
        if settings.reg > 0:
            reg = worst_action_gap(q, z, act, limit, settings.reg_steps, gen)
        opt.zero_grad()
        (td + settings.reg * reg).backward()
        opt.step()
        trace.append(td.item())
        with torch.no_grad():
            for p, p_target in zip(q.parameters(), target.parameters()):
                p_target.mul_(1 - settings.tau).add_(settings.tau * p)
    q.requires_grad_(False)
    window = max(1, len(trace) // 10)  # the TD loss of the last tenth against the tenth before it
    last, before = float(np.mean(trace[-window:])), float(np.mean(trace[-2 * window : -window] or trace[-window:]))
    return q, {
        "transitions": float(n),
        "td_loss": td.item(),
        "regulariser": reg.item(),
        "td_loss_last_tenth": last,
        "td_loss_tenth_before": before,
    }


def worst_action_gap(q: SarsaQ, z: Tensor, a: Tensor, limit: Tensor, steps: int, gen: torch.Generator) -> Tensor:
    """mean (Q(z, a~) - Q(z, a))^2 at the a~ of the ball |a~ - a| <= limit that projected signed ascent finds."""
    base = q(z, a)
    delta = limit * (torch.rand(a.shape, generator=gen, dtype=a.dtype) * 2 - 1)
    for _ in range(steps):
        d = delta.detach().requires_grad_(True)
        (g,) = torch.autograd.grad((q(z, a + d) - base.detach()).pow(2).sum(), d)
        delta = torch.maximum(torch.minimum(delta + STEP_FACTOR * limit / steps * g.sign(), limit), -limit)
    return (q(z, a + delta.detach()) - base).pow(2).mean()


def robust_sarsa_critic(
    model: Model, env: EnvLike | EnvSource, agent: int, policy: Any, settings: SarsaSettings, seed: int
) -> tuple[Any, dict[str, Any]]:
    """The learned Q^pi of ``agent`` as the attack's critic (z, action) -> value, and what the fit did.

    The summary compares Q at each episode's first step with the discounted return that episode
    actually obtained (a check that Q learned the policy's value, not only a low TD loss).
    """
    episodes = rollout(model, env, agent, settings.episodes, seed)
    data = transitions(episodes, model.config.gamma, settings.n_step)
    q, fitted = fit(data, policy, model.spec.act_limit, settings, seed)
    gamma = model.config.gamma
    starts = [float(np.sum(gamma ** np.arange(len(rewards)) * rewards)) for _, rewards, _ in episodes]
    first = data["start"]
    with torch.no_grad():
        q_start = q(data["z"][first], policy(data["z"][first]).double()).numpy()
    q_mean, obtained = float(q_start.mean()), float(np.mean(starts))
    drift = abs(fitted["td_loss_last_tenth"] - fitted["td_loss_tenth_before"]) / max(
        fitted["td_loss_tenth_before"], 1e-12
    )
    value_error = abs(q_mean - obtained) / max(abs(obtained), 1.0)
    summary = {
        "settings": settings.record(),
        **fitted,
        "q_start": q_mean,
        "discounted_return_start": obtained,
        "td_drift": drift,
        "value_error": value_error,
        "converged": bool(drift <= CONVERGED_DRIFT and value_error <= CONVERGED_VALUE_ERROR),
    }
    return (lambda z, action: q(z.double(), action.double())), summary


CONVERGED_DRIFT = 0.1
"""A fit has converged when its TD loss moved by at most this share between the last two tenths of the fit ..."""
CONVERGED_VALUE_ERROR = 0.25
"""... and Q at the episodes' first steps is within this share of the discounted return they obtained."""
