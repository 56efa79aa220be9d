"""The NumPy acting path computes the same function as the torch actor."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from qcsane import QCSANE, Config


@pytest.mark.parametrize("preset", ["qc-sane", "popsan", "sac"])
def test_numpy_policy_equals_torch_actor(walker_spec, cpu, preset) -> None:
    agent = QCSANE(walker_spec, Config.preset(preset, hidden_sizes=(64, 64)), cpu).to(torch.float64)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((32, walker_spec.obs_dim)).clip(-3, 3)
    for member in range(agent.config.n_agents):
        agent.selected = member
        torch_det = agent.act(obs, deterministic=True)
        np.testing.assert_allclose(agent.act_fast(obs, deterministic=True), torch_det, rtol=1e-9, atol=1e-12)
        torch.manual_seed(7)
        torch_sto = agent.act(obs, deterministic=False)
        torch.manual_seed(7)
        np.testing.assert_allclose(agent.act_fast(obs, deterministic=False), torch_sto, rtol=1e-9, atol=1e-12)


def test_numpy_policy_sees_optimiser_steps(walker_spec, batch, cpu) -> None:
    agent = QCSANE(walker_spec, Config(hidden_sizes=(32, 32), batch_size=16, replay_size=64), cpu)
    obs = np.full((1, walker_spec.obs_dim), 0.5, dtype=np.float32)
    before = agent.act_fast(obs, True).copy()  # builds the cached policy
    for _ in range(30):
        agent.update(batch(walker_spec, 16))
    assert not np.allclose(agent.act_fast(obs, True), before)
    np.testing.assert_allclose(agent.act_fast(obs, True), agent.act(obs, True), rtol=1e-5, atol=1e-6)


def test_acting_off_a_cpu_device_uses_a_mirror_refreshed_after_each_round(walker_spec, batch, cpu) -> None:
    model = QCSANE(walker_spec, Config(hidden_sizes=(32, 32), batch_size=16, replay_size=64), cpu)
    model.device = torch.device("cuda")  # as if the weights lived on a GPU: act_fast then acts from a CPU copy
    obs = np.full((1, walker_spec.obs_dim), 0.3, dtype=np.float32)
    live = model.actor.numpy_policy(0)
    first = model.act_fast(obs, True)
    assert model.policy.mirror is not None and model.policy.mirror is not model.actor
    np.testing.assert_array_equal(first, live.act(obs))
    model.device = torch.device("cpu")  # the update itself runs where the weights are
    for _ in range(5):
        model.update(batch(walker_spec, 16))
    model.device = torch.device("cuda")
    assert model.policy.stale
    after = model.act_fast(obs, True)  # the first action after a round refreshes the copy
    assert not model.policy.stale and not np.allclose(after, first)
    np.testing.assert_array_equal(after, live.act(obs))
