"""Learning diagnostics of every epoch: what a reader needs to see why a variant learns as it does.

Computed at the end of each epoch, after the test and the held-out episodes, from nothing
the training draws on (no torch RNG, no replay sampler: the loop's streams are untouched,
so turning them off or on changes no other column of ``metrics.csv``):

* ``critic_q``, ``mc_return``, ``critic_bias``: the critics' estimate against the return
  actually obtained, as the TD3 and TQC papers measure over- and under-estimation. States:
  every state of the epoch's held-out episodes (the selected agent acting
  deterministically); estimate: ``min_j mean_k Q_j^k(s, a)`` (TQC: the mean of all atoms, the
  value its actor maximises) at the action the agent took there; return: the discounted
  return ``G_t = sum_k gamma^k r_{t+k}`` to the episode's end. A state of an episode cut by
  a time limit is used only if the discount mass past the cut is below 1% (``gamma^(T-t) <
  0.01``), since its return misses the tail. The critics estimate a *soft* value, which
  includes the entropy bonus ``-alpha log pi`` of later actions; ``G`` does not, so a policy
  with more entropy shows a larger positive bias for that reason alone (about
  ``alpha gamma H / (1 - gamma)`` for an entropy H per step).
* ``dq_da_norm``: the size of the actors' learning signal, ``|| dQ/da ||_2`` of that same
  critic value at each agent's deterministic action, averaged over agents and over
  ``DIAGNOSTIC_STATES`` replay states drawn with the epoch's own seed (seed stream
  ``DIAGNOSTICS``).
* ``agent_diversity``: the mean Euclidean distance between two agents' deterministic actions
  on those replay states, over every pair of agents (empty for one agent).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from qcsane import losses
from qcsane.buffer import ReplayBuffer
from qcsane.model import Model
from qcsane.seeds import SeedStream, derive_seed

DIAGNOSTIC_STATES = 256
"""Replay states per epoch for dq_da_norm and agent_diversity."""
TAIL_MASS = 0.01
"""A truncated episode's state is used for the bias only if gamma^(steps left) is below this."""
COLUMNS = ("critic_q", "mc_return", "critic_bias", "dq_da_norm", "agent_diversity")


@dataclass
class Trajectories:
    """What :func:`qcsane.evaluation.run_episodes` shows an observer, kept per episode."""

    obs: dict[int, list[np.ndarray]] = field(default_factory=dict)
    actions: dict[int, list[np.ndarray]] = field(default_factory=dict)
    rewards: dict[int, list[float]] = field(default_factory=dict)
    truncated: dict[int, bool] = field(default_factory=dict)

    def observe(self, episode: int, z: np.ndarray, action: np.ndarray, reward: float, term: bool, trunc: bool) -> None:
        self.obs.setdefault(episode, []).append(np.array(z))
        self.actions.setdefault(episode, []).append(np.array(action))
        self.rewards.setdefault(episode, []).append(reward)
        self.truncated[episode] = trunc and not term


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_t + gamma G_{t+1} for every step of one episode (G after its end = 0)."""
    out = np.zeros(len(rewards), dtype=np.float64)
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = float(rewards[t]) + gamma * running
        out[t] = running
    return out


def complete_returns(length: int, truncated: bool, gamma: float) -> int:
    """How many leading states of an episode have a return that is complete (see :data:`TAIL_MASS`)."""
    if not truncated:
        return length
    if gamma >= 1.0:
        return 0
    if gamma <= 0.0:
        return length
    missing = math.ceil(math.log(TAIL_MASS) / math.log(gamma))  # steps until gamma^k < TAIL_MASS
    return max(0, length - missing)


def critic_value(model: Model, obs: torch.Tensor, act: torch.Tensor, frozen: bool = False) -> torch.Tensor:
    """The value the actors maximise, min_j mean_k Q_j^k(s, a) (TQC: mean of atoms), for rows of obs and act."""
    return losses.actor_values(model.critic(obs, act, frozen=frozen), model.config.critic_loss)


def critic_bias(model: Model, trajectories: Trajectories, gamma: float) -> dict[str, float]:
    """Mean critic estimate, mean discounted return and their difference on the recorded states."""
    obs, act, ret = [], [], []
    for k, rewards in trajectories.rewards.items():
        keep = complete_returns(len(rewards), trajectories.truncated.get(k, False), gamma)
        if keep == 0:
            continue
        ret.append(discounted_returns(np.asarray(rewards), gamma)[:keep])
        obs.append(np.asarray(trajectories.obs[k][:keep]))
        act.append(np.asarray(trajectories.actions[k][:keep]))
    if not ret:
        return {"critic_q": math.nan, "mc_return": math.nan, "critic_bias": math.nan}
    g = np.concatenate(ret)
    as_tensor = lambda x: torch.as_tensor(np.concatenate(x), device=model.device, dtype=model.dtype)  # noqa: E731
    with torch.no_grad():
        q = critic_value(model, as_tensor(obs), as_tensor(act)).double().cpu().numpy()
    return {"critic_q": float(q.mean()), "mc_return": float(g.mean()), "critic_bias": float((q - g).mean())}


def diagnostic_states(buffer: ReplayBuffer, seed: int, epoch: int, count: int = DIAGNOSTIC_STATES) -> np.ndarray:
    """Normalised replay states of this epoch's diagnostics, drawn with their own generator."""
    rng = np.random.default_rng(derive_seed(seed, SeedStream.DIAGNOSTICS, epoch))
    idx = rng.integers(0, len(buffer), size=min(count, len(buffer)))
    return buffer.normalizer.normalize(buffer.obs[idx])


def action_signal(model: Model, states: np.ndarray) -> dict[str, float]:
    """dq_da_norm and agent_diversity on normalised states [B, obs] (see the module's docstring)."""
    n, (B, obs_dim) = model.config.n_agents, states.shape
    acts = model.act_all(np.broadcast_to(states, (n, B, obs_dim)).copy(), deterministic=True)  # [n, B, act]
    obs_t = torch.as_tensor(states, device=model.device, dtype=model.dtype).repeat(n, 1)
    act_t = torch.as_tensor(acts.reshape(n * B, -1), device=model.device, dtype=model.dtype).requires_grad_(True)
    with torch.enable_grad():
        value = critic_value(model, obs_t, act_t, frozen=True).sum()
        (grad,) = torch.autograd.grad(value, act_t)
    pairs = [np.linalg.norm(acts[i] - acts[j], axis=-1).mean() for i in range(n) for j in range(i + 1, n)]
    return {
        "dq_da_norm": float(grad.norm(dim=-1).mean()),
        "agent_diversity": float(np.mean(pairs)) if pairs else math.nan,
    }


def epoch_diagnostics(model: Model, buffer: ReplayBuffer, trajectories: Trajectories, epoch: int) -> dict[str, Any]:
    """Every diagnostic column of one epoch's metrics row."""
    c = model.config
    out = critic_bias(model, trajectories, c.gamma)
    out.update(action_signal(model, diagnostic_states(buffer, c.seed, epoch)))
    return out
