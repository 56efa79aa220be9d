"""Python API: save/load round trips, predict (SB3-compatible), batched evaluation, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from qcsane import QCSANE, Config, ModelError, Runtime, bench
from qcsane.envs import EnvError, check_env_id
from qcsane.evaluation import Episode, epoch_test_episodes, run_episodes, run_episodes_sequential

ENV = "InvertedPendulum-v5"
SMALL = dict(hidden_sizes=(32, 32), batch_size=16, replay_size=200)
CPU = Runtime("cpu", "stacked")


def trained_agent(preset: str = "qc-sane") -> QCSANE:
    agent = QCSANE(ENV, Config.preset(preset, **SMALL), CPU)
    rng = np.random.default_rng(0)
    for _ in range(100):
        agent.normalizer.observe(rng.standard_normal(4) * 0.2)
    for step in range(5):
        agent.update(bench.random_batch(agent.spec, 16, seed=step, done_fraction=0.1))
    agent.select([0.0, 1.0, 0.5][: agent.config.n_agents])
    return agent


@pytest.mark.slow
def test_save_load_round_trip_acts_identically(tmp_path) -> None:
    agent = trained_agent()
    agent.save(tmp_path / "m.pt")
    loaded = QCSANE.load(tmp_path / "m.pt", device="cpu", runtime=Runtime(backend="compiled"))
    assert loaded.runtime == Runtime("cpu", "compiled")  # another backend than it was trained with
    assert loaded.selected == agent.selected == 1
    obs = np.random.default_rng(1).standard_normal((7, 4))
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], agent.predict(obs, deterministic=True)[0])
    torch.manual_seed(3)
    a = agent.predict(obs)[0]
    torch.manual_seed(3)
    np.testing.assert_array_equal(loaded.predict(obs)[0], a)
    for p, q in zip(agent.critic.parameters(), loaded.critic.parameters()):
        assert torch.equal(p, q)
    np.testing.assert_array_equal(loaded.normalizer.mean, agent.normalizer.mean)


def test_predict_single_and_batch_and_bad_input() -> None:
    agent = trained_agent("sac")
    obs = np.random.default_rng(2).standard_normal((3, 4))
    batch, state = agent.predict(obs, deterministic=True)
    assert batch.shape == (3, 1) and state is None
    single, _ = agent.predict(obs[1], deterministic=True)
    assert single.shape == (1,)
    np.testing.assert_allclose(single, batch[1], rtol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        agent.predict(np.zeros(5))
    with pytest.raises(ValueError, match="NaN or inf"):
        agent.predict(np.array([0.0, np.nan, 0.0, 0.0]))


def test_sb3_evaluate_policy_plays_the_episodes_predict_plays() -> None:
    """SB3's evaluate_policy on our model returns exactly the returns of stepping predict by hand."""
    import gymnasium as gym
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    agent = trained_agent()
    venv = make_vec_env(ENV, n_envs=1, seed=5)
    returns, lengths = evaluate_policy(agent, venv, n_eval_episodes=3, deterministic=True, return_episode_rewards=True)
    env, by_hand = gym.make(ENV), []
    obs, _ = env.reset(seed=5)  # SB3 seeds the first reset with seed + rank, later ones continue its stream
    for _ in range(3):
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(agent.predict(obs, deterministic=True)[0])
            total, done = total + float(reward), terminated or truncated
        by_hand.append(total)
        obs, _ = env.reset()
    np.testing.assert_allclose(returns, by_hand)
    assert len(set(lengths)) > 1 or lengths[0] > 1


def test_batched_test_episodes_equal_sequential_ones() -> None:
    agent = trained_agent()
    episodes = epoch_test_episodes(3, 3, run_seed=0, epoch=2)
    batched = run_episodes(agent, ENV, episodes, max_ep_len=300)
    sequential = run_episodes_sequential(agent, ENV, episodes, max_ep_len=300)
    np.testing.assert_array_equal(batched[0], sequential[0])
    np.testing.assert_array_equal(batched[1], sequential[1])


def test_batched_equals_sequential_on_hopper_with_corruption_and_action_noise() -> None:
    agent = QCSANE("Hopper-v5", Config.preset("qc-sane", **SMALL), CPU)

    def corrupt(o, rng):
        o = o.copy()
        o[2] += rng.normal(0.0, 0.5)
        return o

    episodes = [Episode(i % 3, 100 + i, corrupt, noise_seed=i, action_noise=0.2 * (i % 2)) for i in range(6)]
    batched = run_episodes(agent, "Hopper-v5", episodes, max_ep_len=200)
    sequential = run_episodes_sequential(agent, "Hopper-v5", episodes, max_ep_len=200)
    np.testing.assert_array_equal(batched[0], sequential[0])


def test_missing_corrupt_and_mismatched_models_are_refused(tmp_path) -> None:
    with pytest.raises(ModelError, match="no model"):
        QCSANE.load(tmp_path / "absent.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(ModelError, match="not a readable qcsane model"):
        QCSANE.load(tmp_path / "bad.pt")
    agent = trained_agent()
    agent.save(tmp_path / "m.pt")
    with pytest.raises(ModelError, match="trained on InvertedPendulum-v5"):
        QCSANE.load(tmp_path / "m.pt", env="Hopper-v5")


@pytest.mark.parametrize(
    "env_id, match",
    [("NoSuchEnv-v0", "is not a registered Gymnasium id"), ("CartPole-v1", "action space must be a 1-D Box")],
)
def test_unusable_environments_are_refused(env_id, match) -> None:
    with pytest.raises(EnvError, match=match):
        check_env_id(env_id)


def test_asymmetric_action_bounds_are_rescaled() -> None:
    import gymnasium as gym

    from qcsane.envs import make_env, space_spec

    class Asym(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (2,))
        action_space = gym.spaces.Box(np.array([0.0, -2.0], np.float32), np.array([1.0, 4.0], np.float32))

    gym.register("QcsaneAsym-v0", entry_point=lambda: Asym())
    env = make_env("QcsaneAsym-v0")
    assert space_spec(env).act_high == (1.0, 1.0)


def test_max_ep_len_caps_but_never_extends_the_registered_time_limit() -> None:
    from qcsane.envs import episode_limit, make_env

    assert episode_limit("Reacher-v5", 1000) == 50
    assert episode_limit("Walker2d-v5", 1000) == 1000
    assert episode_limit("Walker2d-v5", 300) == 300
    env = make_env("Reacher-v5", max_episode_steps=1000)
    env.reset(seed=0)
    steps = 0
    while True:
        steps += 1
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            break
    assert steps == 50 and truncated


def _equal(a, b) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


@pytest.mark.slow
def test_model_state_is_one_enumeration_saved_and_restored_part_by_part(tiny_agent) -> None:
    """model_state and load_model_state read one table (model_file.STATE): a part written and not read back, or a key
    written outside the table, fails here. Every part of the second model differs before the load."""
    from qcsane.model_file import STATE
    from qcsane.rundir.zoo import TRAINING_ONLY

    trained, fresh = tiny_agent("qc-sane", alpha_auto=True), tiny_agent("qc-sane", alpha_auto=True, seed=1)
    trained.learn(200)  # optimiser moments, normaliser statistics, steps, updates, a learned alpha
    trained.selected = 2
    state = trained.model_state()
    assert set(state) == {"format", "config", "spec", *(part.name for part in STATE)}
    assert set(TRAINING_ONLY) < {part.name for part in STATE}
    assert [part.name for part in STATE if _equal(part.get(trained), part.get(fresh))] == []
    fresh.load_model_state(state)
    assert [part.name for part in STATE if not _equal(part.get(trained), part.get(fresh))] == []
