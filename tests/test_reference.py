"""The stacked update computes the function of the reference (published structure), for every loss and actor.

Tolerances: float64, and Adam divides by sqrt(v): where a gradient is near zero, rounding
differences of 1e-16 in it become 1e-11 in the step. A real difference moves weights by ~lr = 1e-4.
"""

from __future__ import annotations

import pytest
import torch

from qcsane import QCSANE, Config, Model
from qcsane.bench import reference_of
from qcsane.reference import ReferenceQCSANE


def assert_same_weights(model: Model, ref: ReferenceQCSANE) -> None:
    for i, agent in enumerate(ref.agents):
        for name, value in model.actor.member_state(i).items():
            torch.testing.assert_close(agent.state_dict()[name], value, rtol=1e-7, atol=1e-9, msg=f"agent {i} {name}")
    for stack, nets in ((model.critic, ref.critics), (model.critic_target, ref.targets)):
        for j, q in enumerate(nets):
            for name, value in stack.member_state(j).items():
                torch.testing.assert_close(q.net.state_dict()[name], value, rtol=1e-7, atol=1e-9, msg=f"{j} {name}")


def train_both(model: Model, ref: ReferenceQCSANE, batch, steps: int = 4) -> None:
    """The same batches and noise through both updates; losses and weights must agree."""
    for step in range(steps):
        data = batch(model.spec, 24, seed=step)
        noise = model.draw_noise(24)
        stats = model.update(data, noise)
        ref_stats = ref.update(model.batch_to_tensors(data), noise)
        torch.testing.assert_close(stats["loss_q"], ref_stats["loss_q"], rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(stats["loss_pi"], ref_stats["loss_pi"], rtol=1e-9, atol=1e-12)
    assert_same_weights(model, ref)


@pytest.mark.parametrize(
    "preset, loss, auto",
    [
        ("qc-sane", "quantile", False),
        ("qc-sane", "mse", False),
        ("qc-sane", "tqc", False),
        ("qc-sane", "quantile_per_head", False),
        ("sac", "mse", False),
        ("qc-sane", "quantile", True),
        ("sac", "mse", True),
    ],
)
def test_stacked_update_equals_reference_update(walker_spec, batch, cpu, preset, loss, auto) -> None:
    cfg = Config.preset(
        preset, critic_loss=loss, hidden_sizes=(48, 40), batch_size=24, replay_size=100, seed=2, alpha_auto=auto
    )
    model = QCSANE(walker_spec, cfg, cpu).to(torch.float64)
    model.selected = cfg.n_agents - 1
    ref = reference_of(model)
    train_both(model, ref, batch)
    if auto:  # the learned alpha moved, and both moved it alike
        assert model.alpha != cfg.alpha and ref.log_alpha is not None
        torch.testing.assert_close(model.log_alpha[0], ref.log_alpha, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("change", [dict(gamma=0.98), dict(alpha=0.1), dict(quantiles=(0.1, 0.5, 0.8))])
def test_a_wrong_formula_is_caught(walker_spec, batch, cpu, change) -> None:
    """The comparison can fail: a reference computing another target or loss is told apart."""
    model = QCSANE(walker_spec, Config(hidden_sizes=(16, 16), batch_size=24, replay_size=32), cpu).to(torch.float64)
    ref = reference_of(model)
    ref.config = ref.config.replace(**change)
    ref.kappa = torch.tensor(ref.config.quantiles, dtype=torch.float64)
    with pytest.raises(AssertionError):
        train_both(model, ref, batch)


def test_a_wrong_entropy_target_is_caught(walker_spec, batch, cpu) -> None:
    cfg = Config(hidden_sizes=(16, 16), batch_size=24, replay_size=32, alpha_auto=True)
    model = QCSANE(walker_spec, cfg, cpu).to(torch.float64)
    ref = reference_of(model)
    ref.target_entropy += 1.0
    with pytest.raises(AssertionError):
        train_both(model, ref, batch)
