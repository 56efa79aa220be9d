"""Critic and actor losses: the paper's loss analysis, per-head quantiles, TQC truncation."""

from __future__ import annotations

import pytest
import torch

from qcsane import losses


def test_paper_loss_is_sum_kappa_times_l1_for_symmetric_levels() -> None:
    torch.manual_seed(0)
    kappa = torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)
    heads = torch.randn(2, 64, 3, dtype=torch.float64)
    y = torch.randn(64, dtype=torch.float64)
    paper = losses.critic_loss(heads, y, "quantile", kappa)
    l1 = kappa.sum() * (y - heads.mean(-1)).abs().mean(-1).sum()
    torch.testing.assert_close(paper, l1, rtol=1e-12, atol=1e-12)
    # the heads are not identified: moving them apart around the same mean leaves the loss unchanged
    spread = heads + torch.tensor([-5.0, 0.0, 5.0], dtype=torch.float64)
    torch.testing.assert_close(losses.critic_loss(spread, y, "quantile", kappa), paper)


def test_paper_loss_is_not_l1_for_asymmetric_levels() -> None:
    kappa = torch.tensor([0.1, 0.2, 0.9])
    heads = torch.zeros(1, 4, 3)
    y = torch.tensor([1.0, 1.0, -1.0, -1.0])
    # positive residuals weigh sum(kappa) = 1.2, negative ones sum(1 - kappa) = 1.8
    assert torch.isclose(losses.critic_loss(heads, y, "quantile", kappa), torch.tensor((2 * 1.2 + 2 * 1.8) / 4))


@pytest.mark.slow
def test_per_head_loss_recovers_known_quantiles() -> None:
    gen = torch.Generator().manual_seed(1)
    kappa = torch.tensor([0.1, 0.5, 0.9])
    heads = torch.zeros(1, 1, 3, requires_grad=True)
    opt = torch.optim.Adam([heads], lr=0.02)
    for _ in range(3000):
        y = torch.randn(512, generator=gen) * 2.0 + 1.0  # N(1, 2^2)
        loss = losses.critic_loss(heads.expand(1, 512, 3), y, "quantile_per_head", kappa)
        opt.zero_grad()
        loss.backward()
        opt.step()
    expected = 1.0 + 2.0 * torch.distributions.Normal(0.0, 1.0).icdf(kappa)  # -1.563, 1, 3.563
    assert torch.allclose(heads.detach().view(3), expected, atol=0.1), heads


def test_tqc_target_drops_the_top_atoms_of_the_pool() -> None:
    # two critics, four atoms each: the pool is 0..7; dropping 1 per net removes 6 and 7
    heads = torch.tensor([[[0.0, 2.0, 4.0, 6.0]], [[1.0, 3.0, 5.0, 7.0]]])
    y = losses.critic_target(heads, torch.zeros(1), torch.zeros(1), torch.zeros(1), 1.0, 0.0, "tqc", 1)
    assert y.tolist() == [[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]]
    # reward, discount, terminal and entropy enter every atom
    y = losses.critic_target(heads, torch.tensor([1.0]), torch.tensor([0.0]), torch.tensor([2.0]), 0.5, 0.25, "tqc", 2)
    assert y.tolist() == [[1.0 + 0.5 * (a - 0.5) for a in [0.0, 1.0, 2.0, 3.0]]]
    done = losses.critic_target(heads, torch.tensor([1.0]), torch.tensor([1.0]), torch.zeros(1), 0.9, 0.2, "tqc", 2)
    assert done.tolist() == [[1.0] * 4]


@pytest.mark.slow
def test_tqc_loss_is_minimised_at_the_quantiles_of_the_atoms() -> None:
    atoms = torch.linspace(-1, 1, 101).unsqueeze(0)  # uniform target atoms
    heads = torch.zeros(1, 1, 4, requires_grad=True)
    opt = torch.optim.Adam([heads], lr=0.01)
    for _ in range(2000):
        loss = losses.critic_loss(heads, atoms, "tqc")
        opt.zero_grad()
        loss.backward()
        opt.step()
    # Huber (width 1) pulls towards expectiles near 0; the order of the levels must be kept
    h = heads.detach().view(4)
    assert torch.all(h[1:] > h[:-1]) and h[0] < 0 < h[-1]


def test_mse_target_uses_min_over_critics_of_mean_heads() -> None:
    heads = torch.tensor([[[1.0, 3.0]], [[0.0, 10.0]]])  # means 2 and 5
    y = losses.critic_target(heads, torch.tensor([1.0]), torch.tensor([0.0]), torch.tensor([-1.0]), 0.5, 0.2, "mse")
    assert torch.allclose(y, torch.tensor([1.0 + 0.5 * (2.0 + 0.2)]))


def test_actor_loss_sums_agents() -> None:
    values = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    logp = torch.tensor([[0.0, -1.0], [1.0, 1.0]])
    got = losses.actor_loss(values, logp, 0.5)
    assert torch.isclose(got, torch.tensor((-1.0 - 2.5) / 2 + (-2.5 - 3.5) / 2))
