"""One update step: what it changes, what it leaves, the ensemble and selection, every preset."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from qcsane import QCSANE, Model, Runtime, losses
from qcsane.config import PRESETS, Config
from qcsane.envs import space_spec

SMALL = dict(hidden_sizes=(32, 32), batch_size=16, replay_size=100)
EAGER, COMPILED = Runtime("cpu", "stacked"), Runtime("cpu", "compiled")


def make_model(spec, config, runtime=EAGER) -> Model:
    return QCSANE(spec, config, runtime)


@pytest.mark.parametrize("loss", ["quantile", "quantile_per_head", "tqc", "mse"])
def test_update_changes_every_trainable_parameter_and_moves_targets_by_tau(walker_spec, batch, loss) -> None:
    agent = make_model(walker_spec, Config.preset("qc-sane", critic_loss=loss, **SMALL)).to(torch.float64)
    actor0 = {k: v.clone() for k, v in agent.actor.state_dict().items()}
    critic0 = {k: v.clone() for k, v in agent.critic.state_dict().items()}
    target0 = {k: v.clone() for k, v in agent.critic_target.state_dict().items()}
    agent.update(batch(walker_spec, 16))
    for name, p in agent.actor.named_parameters():
        for m in range(agent.config.n_agents):
            assert not torch.equal(p[m], actor0[name][m]), f"agent {m} parameter {name} did not change"
    for name, p in agent.critic.named_parameters():
        for j in range(agent.config.n_critics):
            assert not torch.equal(p[j], critic0[name][j]), f"critic {j} parameter {name} did not change"
    for name, p in agent.critic_target.named_parameters():
        assert p.grad is None, f"target parameter {name} received a gradient"
        expected = target0[name] + agent.config.tau * (agent.critic.state_dict()[name] - target0[name])
        torch.testing.assert_close(p, expected, rtol=0, atol=1e-15)


def test_actor_loss_does_not_touch_critic_gradients(walker_spec, batch) -> None:
    """After an update the critics hold the gradient of the critic loss alone."""
    cfg = Config.preset("qc-sane", **SMALL)
    agent, ref = make_model(walker_spec, cfg), make_model(walker_spec, cfg)
    data = batch(walker_spec, 16)
    noise = agent.draw_noise(16)
    agent.update(data, noise)
    b = ref.batch_to_tensors(data)
    with torch.no_grad():
        a2, logp2 = ref.actor(b["next_obs"].unsqueeze(0), eps=noise["next"], member=0)
        y = losses.critic_target(
            ref.critic_target(b["next_obs"], a2[0]),
            b["rew"],
            b["done"],
            logp2[0],
            cfg.gamma,
            cfg.alpha,
            cfg.critic_loss,
        )
    losses.critic_loss(ref.critic(b["obs"], b["act"]), y, cfg.critic_loss, ref.kappa).backward()
    for p, q in zip(agent.critic.parameters(), ref.critic.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize(
    "runtime", [EAGER, pytest.param(COMPILED, marks=pytest.mark.slow)], ids=["stacked", "compiled"]
)
def test_update_is_deterministic_given_seed_and_noise(walker_spec, batch, runtime) -> None:
    a = make_model(walker_spec, Config.preset("qc-sane", seed=3, **SMALL), runtime)
    b = make_model(walker_spec, Config.preset("qc-sane", seed=3, **SMALL), runtime)
    data = batch(walker_spec, 16)
    noise = a.draw_noise(16)
    a.update(data, noise)
    b.update(data, noise)
    for pa, pb in zip(a.actor.parameters(), b.actor.parameters()):
        assert torch.equal(pa, pb)


def test_agents_differ_and_select_switches_the_acting_agent(walker_spec) -> None:
    agent = make_model(walker_spec, Config.preset("qc-sane", **SMALL))
    obs = np.zeros((1, walker_spec.obs_dim), dtype=np.float32) + 0.3
    acts = [agent.act(obs, deterministic=True, agent=i) for i in range(3)]
    assert not np.allclose(acts[0], acts[1]) and not np.allclose(acts[1], acts[2])
    assert agent.selected == 0
    np.testing.assert_array_equal(agent.act(obs, True), acts[0])
    assert agent.select([1.0, 5.0, 2.0]) == 1
    np.testing.assert_array_equal(agent.act(obs, True), acts[1])
    with pytest.raises(ValueError, match="one return per agent"):
        agent.select([1.0, 2.0])


def test_critic_target_uses_the_selected_agent(walker_spec, batch) -> None:
    """The same batch and noise: the critics' loss (of the target y, built with the selected agent's a') differs.
    Not the parameters: Adam's first step is lr * sign(gradient), which two targets often share everywhere."""
    data = batch(walker_spec, 16)
    losses_q = []
    for sel in (0, 2):
        agent = make_model(walker_spec, Config.preset("qc-sane", seed=5, **SMALL))
        agent.selected = sel
        torch.manual_seed(0)
        losses_q.append(float(agent.update(data, agent.draw_noise(16))["loss_q"]))
    assert losses_q[0] != losses_q[1]


@pytest.mark.parametrize("preset", list(PRESETS))
def test_every_preset_builds_and_updates_on_mujoco_spaces(batch, preset) -> None:
    env = gym.make("Hopper-v5")
    spec = space_spec(env, "Hopper-v5")
    agent = make_model(spec, Config.preset(preset, **SMALL))
    stats = agent.update(batch(spec, 16))
    assert all(torch.isfinite(v) for v in stats.values())
    obs, _ = env.reset(seed=0)
    action, _ = agent.predict(obs, deterministic=False)
    assert env.action_space.contains(action.astype(np.float32))
    env.close()


@pytest.mark.slow
def test_compiled_spiking_kernels_compute_the_same_update(walker_spec, batch) -> None:
    """The torch.compile'd kernels (LIF, encoder, bias + SELU) are the eager ones, fused (float64)."""
    plain = make_model(walker_spec, Config.preset("qc-sane", seed=8, **SMALL)).to(torch.float64)
    compiled = make_model(walker_spec, Config.preset("qc-sane", seed=8, **SMALL), COMPILED).to(torch.float64)
    assert compiled.actor.mode.compiled and compiled.critic.net.mode.compiled and not plain.actor.mode.compiled
    for step in range(2):
        data = batch(walker_spec, 16, seed=step)
        noise = plain.draw_noise(16)
        plain.update(data, noise)
        compiled.update(data, noise)
    for net in ("actor", "critic", "critic_target"):
        for (name, a), b in zip(getattr(plain, net).named_parameters(), getattr(compiled, net).parameters()):
            torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9, msg=f"{net}.{name}")
