"""The stacked update computes the function of the reference (published structure), for every loss and actor.

Tolerances: float64, and Adam divides by sqrt(v): where a gradient is near zero, rounding
differences of 1e-16 in it become 1e-11 in the step. A real difference moves weights by ~lr = 1e-4.
"""

from __future__ import annotations

import pytest
import torch
from helpers import train_both

from qcsane import QCSANE, Config
from qcsane.parity import to_reference
from qcsane.reference import ReferenceQCSANE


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
    ref = to_reference(model)
    train_both(model, ref, batch)
    if auto:  # the learned alpha moved, and both moved it alike
        assert model.alpha != cfg.alpha and ref.log_alpha is not None
        torch.testing.assert_close(model.log_alpha[0], ref.log_alpha, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("change", [dict(gamma=0.98), dict(alpha=0.1), dict(quantiles=(0.1, 0.5, 0.8))])
def test_a_wrong_formula_is_caught(walker_spec, batch, cpu, change) -> None:
    """The comparison can fail: a reference computing another target or loss is told apart."""
    model = QCSANE(walker_spec, Config(hidden_sizes=(16, 16), batch_size=24, replay_size=32), cpu).to(torch.float64)
    ref = to_reference(model)
    ref.config = ref.config.replace(**change)
    ref.kappa = torch.tensor(ref.config.quantiles, dtype=torch.float64)
    with pytest.raises(AssertionError):
        train_both(model, ref, batch)


def test_a_wrong_entropy_target_is_caught(walker_spec, batch, cpu) -> None:
    cfg = Config(hidden_sizes=(16, 16), batch_size=24, replay_size=32, alpha_auto=True)
    model = QCSANE(walker_spec, cfg, cpu).to(torch.float64)
    ref = to_reference(model)
    ref.target_entropy += 1.0
    with pytest.raises(AssertionError):
        train_both(model, ref, batch)


@pytest.mark.parametrize("preset, loss", [("qc-sane", "quantile"), ("qc-sane", "tqc"), ("sac", "mse")])
def test_the_differentiable_policy_is_the_references_in_value_and_observation_gradient(
    walker_spec, cpu, preset, loss
) -> None:
    """What the attacks follow: the fast path's gradient with respect to the observation is the reference's."""
    cfg = Config.preset(preset, critic_loss=loss, hidden_sizes=(24, 20), batch_size=8, replay_size=32, seed=4)
    model = QCSANE(walker_spec, cfg, cpu).to(torch.float64)
    agent = cfg.n_agents - 1
    ref = to_reference(model)
    policy, value = model.differentiable(agent)
    z = torch.randn(7, walker_spec.obs_dim, dtype=torch.float64, generator=torch.Generator().manual_seed(3))

    def grads(pi, q):
        x = z.clone().requires_grad_(True)
        action = pi(x)
        (g_pi,) = torch.autograd.grad(action.sum(), x)
        x = z.clone().requires_grad_(True)
        v = q(x, torch.tanh(x[:, : walker_spec.act_dim]))
        (g_q,) = torch.autograd.grad(v.sum(), x)
        return action.detach(), v.detach(), g_pi, g_q

    got = grads(policy, value)
    net = ref.agents[agent]
    want = grads(lambda x: net(x, None)[0], lambda x, a: ref.actor_value([c(x, a) for c in ref.critics]))
    for g, w, name in zip(got, want, ("action", "value", "d action / d obs", "d value / d obs")):
        torch.testing.assert_close(g, w, rtol=1e-9, atol=1e-12, msg=name)
    assert got[2].abs().sum() > 0 and all(p.grad is None for p in model.actor.parameters())


# ---------------------------------------------------------------- the whole loop
LOOP = dict(
    hidden_sizes=(16, 16), batch_size=32, replay_size=1000, steps_per_epoch=150, start_steps=100,
    update_after=100, update_every=50, num_test_episodes=2, max_ep_len=60, seed=5,
)  # fmt: skip
# What both loops log, compared to rtol 1e-9 (float64): returns, selection, training-episode
# means, update counts and the mean losses, Q, log-probability of every epoch.
COMPARED = (
    "step", "epoch", "eval_return_agent0", "eval_return_agent1", "eval_return_agent2", "eval_return_selected",
    "eval_return_heldout", "selected_agent", "train_episode_return", "updates", "loss_q", "loss_pi", "q", "logp",
)  # fmt: skip


def both_loops(cpu, tmp_path, total: int, change=None) -> tuple[list[dict], list[dict]]:
    """The reference loop and ``qcsane train --backend stacked``'s Trainer from the same weights and generator."""
    from qcsane.reference.loop import train

    cfg = Config.preset("qc-sane", **LOOP)
    model = QCSANE("InvertedPendulum-v5", cfg, cpu).to(torch.float64)
    ref = to_reference(model)
    if change is not None:
        change(ref)
    state = torch.get_rng_state()
    torch.set_rng_state(model.init_rng_state)
    ref_rows = train("InvertedPendulum-v5", cfg, total_steps=total, dtype=torch.float64, ref=ref)
    torch.set_rng_state(state)
    rows: list[dict] = []
    model.learn(total_timesteps=total, callback=rows.append, run_dir=tmp_path / "run", tensorboard=False)
    return ref_rows, rows


def assert_same_rows(ref_rows: list[dict], rows: list[dict]) -> None:
    assert len(ref_rows) == len(rows)
    for ref_row, row in zip(ref_rows, rows):
        for key in COMPARED:
            assert row[key] == pytest.approx(ref_row[key], rel=1e-9, abs=1e-12), (row["step"], key)


@pytest.mark.slow
def test_reference_loop_logs_the_metrics_of_the_stacked_trainer(cpu, tmp_path) -> None:
    assert_same_rows(*both_loops(cpu, tmp_path, 450))  # three epochs, 350 updates, selections


@pytest.mark.slow
def test_a_changed_reference_loop_is_caught(cpu, tmp_path) -> None:
    """Negative control: the reference with a different discount logs other metrics, and the comparison fails."""
    import dataclasses

    def discount(ref: ReferenceQCSANE) -> None:
        ref.config = dataclasses.replace(ref.config, gamma=0.98)

    with pytest.raises(AssertionError):
        assert_same_rows(*both_loops(cpu, tmp_path, 150, discount))  # one epoch, 50 updates


@pytest.mark.slow
def test_the_reference_trains_on_its_own_from_the_command_line(tmp_path, capsys) -> None:
    from qcsane.cli import main

    argv = [
        "reference",
        "--env",
        "InvertedPendulum-v5",
        "--total-steps",
        "120",
        "--steps-per-epoch",
        "60",
        "--start-steps",
        "40",
    ]
    argv += ["--update-after", "40", "--update-every", "40", "--batch-size", "16", "--hidden-sizes", "8", "8"]
    argv += ["--num-test-episodes", "1", "--max-ep-len", "30", "--out", str(tmp_path / "ref")]
    assert main(argv) == 0
    rows = (tmp_path / "ref" / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("step,epoch,time_s,eval_return_agent0") and len(rows) == 3
    assert "done: step 120" in capsys.readouterr().out
    assert main(["reference", "--env", "InvertedPendulum-v5", "--total-steps", "0"]) == 2
