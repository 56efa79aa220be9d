"""Critic losses (plain SAC, the paper's quantile loss, per-head quantile regression, TQC).

Shapes: critic heads ``q`` are [m, B, c] (m critics, c heads); targets are built from the
target critics' heads at (s', a') by :func:`critic_target`.

A note on the paper's loss (eq. 2-3, as the published code computes it): the pinball
terms are applied to delta_j = y - mean_k Q_j^k, the same residual for every level, so
sum_k rho_kappa_k(delta) = sum_k kappa_k * |delta| whenever the levels are symmetric
around 0.5 (then sum_k kappa_k = c/2 and the (kappa - 1) branch mirrors the kappa one).
That is an L1 loss on the mean of the heads: only the mean is identified, not the
individual heads. ``quantile_per_head`` and ``tqc`` are the options that do regress
individual quantiles.
"""

from __future__ import annotations

import torch
from torch import Tensor


def pinball(delta: Tensor, kappa: Tensor) -> Tensor:
    """rho_kappa(delta) = max(kappa delta, (kappa - 1) delta), elementwise."""
    return torch.maximum(kappa * delta, (kappa - 1.0) * delta)


def tqc_levels(n: int, device: torch.device | None = None, dtype: torch.dtype | None = None) -> Tensor:
    """Quantile midpoints (2k + 1) / 2n of n atoms."""
    return (torch.arange(n, device=device, dtype=dtype) + 0.5) / n


def critic_target(
    target_heads: Tensor,
    reward: Tensor,
    done: Tensor,
    next_logp: Tensor,
    gamma: float,
    alpha: float | Tensor,
    loss: str,
    drop_per_net: int = 0,
) -> Tensor:
    """Soft Bellman target. [B] for mse/quantile/quantile_per_head, [B, kept atoms] for tqc.

    target_heads [m, B, c] are the target critics at (s', a'), a' ~ pi_selected(s').
    """
    if loss == "tqc":
        m, B, c = target_heads.shape
        atoms = target_heads.permute(1, 0, 2).reshape(B, m * c).sort(dim=-1).values
        atoms = atoms[:, : m * (c - drop_per_net)]
        soft = atoms - alpha * next_logp.unsqueeze(-1)
        return reward.unsqueeze(-1) + gamma * (1.0 - done.unsqueeze(-1)) * soft
    # eq. (3): min over critics of the mean over quantile heads
    q_next = target_heads.mean(-1).min(0).values
    return reward + gamma * (1.0 - done) * (q_next - alpha * next_logp)


def critic_loss(heads: Tensor, target: Tensor, loss: str, kappa: Tensor | None = None) -> Tensor:
    """Sum over critics of each critic's loss, averaged over the batch.

    heads [m, B, c]; target [B] (or [B, atoms] for tqc); kappa [c] for the quantile losses.
    """
    if loss == "mse":
        return ((heads.squeeze(-1) - target) ** 2).mean(-1).sum()
    if loss == "quantile":
        assert kappa is not None
        delta = (target - heads.mean(-1)).unsqueeze(-1)  # [m, B, 1]: one residual for all levels
        return pinball(delta, kappa).sum(-1).mean(-1).sum()
    if loss == "quantile_per_head":
        assert kappa is not None
        delta = target.unsqueeze(-1) - heads  # [m, B, c]: each head against its own level
        return pinball(delta, kappa).sum(-1).mean(-1).sum()
    if loss == "tqc":
        return quantile_huber(heads, target)
    raise ValueError(f"unknown critic loss {loss!r}")


def quantile_huber(heads: Tensor, target_atoms: Tensor, kappa_huber: float = 1.0) -> Tensor:
    """TQC's quantile Huber loss: every head against every kept target atom.

    Averaged over batch, heads and atoms per critic, summed over critics. The sum is the TQC
    paper's (Kuznetsov et al. 2020): each critic minimises its own loss J(psi_n), and a critic's
    parameters get gradient from its term alone. sb3-contrib averages over critics instead,
    which scales each critic's gradient by 1/m; Adam's step is invariant to that scale (up to
    its eps), so the two train the same critics. Summing also matches how the MSE and quantile
    losses here (and SAC's published code) add the critics' losses.
    """
    m, B, c = heads.shape
    delta = target_atoms[None, :, None, :] - heads.unsqueeze(-1)  # [m, B, c, atoms]
    abs_delta = delta.abs()
    huber = torch.where(abs_delta > kappa_huber, abs_delta - 0.5 * kappa_huber, 0.5 * delta**2)
    tau = tqc_levels(c, heads.device, heads.dtype).view(1, 1, c, 1)
    weight = (tau - (delta.detach() < 0).to(heads.dtype)).abs()
    return (weight * huber).mean(dim=(1, 2, 3)).sum()


def actor_values(heads: Tensor, loss: str) -> Tensor:
    """Value the actor maximises from heads [m, ..., c]: min_j mean_k Q_j^k (TQC: mean of all atoms)."""
    if loss == "tqc":
        return heads.mean(-1).mean(0)
    return heads.mean(-1).min(0).values


def actor_loss(values: Tensor, logp: Tensor, alpha: float | Tensor) -> Tensor:
    """Sum over agents of L_pi(theta_i) = mean_batch [alpha log pi_i - Q(s, a_i)]; values, logp [n, B]."""
    return (alpha * logp - values).mean(-1).sum()


def alpha_loss(log_alpha: Tensor, logp: Tensor, target_entropy: float) -> Tensor:
    """SAC's entropy tuning (Haarnoja et al. 2018b): -log(alpha) (log pi + target), averaged over agents and batch.

    Its gradient in log(alpha) is entropy - target: alpha grows while the policies' entropy is
    below the target and shrinks above it. One alpha serves the whole ensemble.
    """
    return -(log_alpha * (logp + target_entropy)).mean()


def firing_penalty(rates: Tensor, form: str, weight: float, target: float, sops_weights: Tensor | None) -> Tensor:
    """Sum over agents of each agent's firing penalty (sparse firing, beyond the paper), from rates [n, P].

    ``rates`` are every population's spikes per neuron per time step on the update's batch (encoder,
    hidden layers, output; :attr:`qcsane.nn.actors.SpikingActor.population_rates`), with gradient.

    * ``rate``: lambda mean_p (r_p - target)_+, each population's rate above the target;
    * ``sops``: lambda (sum_p w_p r_p - target)_+, the synaptic events per action as a multiple of the
      same-size MLP's MACs above the target (w_p: :func:`qcsane.synapses.sops_per_mac`), the count
      that decides the energy once each event costs a weight read.

    A hinge: at or below the target neither the penalty nor its gradient is anything but zero.
    """
    if form == "rate":
        return weight * (rates - target).clamp_min(0.0).mean(-1).sum()
    if form == "sops":
        assert sops_weights is not None
        return weight * ((rates * sops_weights).sum(-1) - target).clamp_min(0.0).sum()
    raise ValueError(f"unknown firing penalty {form!r}")
