"""Any Gymnasium environment: ids, instances (wrappers kept, unregistered classes), factories, eval_env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from qcsane import QCSANE, Config, ModelError
from qcsane.envs import EnvError, EnvSource
from qcsane.errors import TrainingError


class PointMass(gym.Env):
    """An unregistered environment: steer a point to the origin (actions in [-1, 1]^2)."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos, self.t = self.np_random.uniform(-1, 1, 2), 0
        return self._obs(), {}

    def _obs(self):
        return np.array([*self.pos, self.t / 50.0])

    def step(self, action):
        self.pos = self.pos + 0.1 * np.clip(action, -1, 1)
        self.t += 1
        dist = float(np.linalg.norm(self.pos))
        return self._obs(), -dist, dist < 0.05, False, {}


class CountSteps(gym.Wrapper):
    """A user's wrapper: counts the steps it sees, and can return NaN at one of them."""

    def __init__(self, env, nan_at: int | None = None):
        super().__init__(env)
        self.steps, self.nan_at = 0, nan_at

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        self.steps += 1
        if self.steps == self.nan_at:
            obs = obs * np.nan
        return obs, r, term, trunc, info


def test_unregistered_wrapped_env_trains_with_its_wrapper(tiny_agent, tmp_path) -> None:
    env = CountSteps(gym.wrappers.TimeLimit(PointMass(), 40))
    agent = tiny_agent("popsan", env=env)
    assert agent.env_id == "PointMass" and agent.spec.obs_dim == 3
    agent.learn(total_steps=300, run_dir=tmp_path / "run", tensorboard=False)
    assert env.steps == 300  # the user's wrapper saw every training step; test episodes ran on copies
    agent.save(tmp_path / "m.pt")
    loaded = QCSANE.load(tmp_path / "m.pt", env=PointMass)  # a factory: the class itself
    obs = np.zeros((4, 3))
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], agent.predict(obs, deterministic=True)[0])
    loaded.learn(total_steps=150, tensorboard=False)  # and it can go on learning there


def test_nan_from_a_user_wrapper_stops_training_naming_the_step(tiny_agent) -> None:
    env = CountSteps(gym.wrappers.TimeLimit(PointMass(), 40), nan_at=123)
    agent = tiny_agent("popsan", env=env)
    with pytest.raises(TrainingError, match="non-finite observation or reward at step 122"):
        agent.learn(total_steps=300, tensorboard=False)


def test_factory_and_eval_env(tiny_agent) -> None:
    made: list[gym.Env] = []

    def factory() -> gym.Env:
        made.append(CountSteps(gym.wrappers.TimeLimit(PointMass(), 30)))
        return made[-1]

    agent = tiny_agent("sac", env=factory, epochs=1)
    agent.learn(tensorboard=False)
    # one probe, one training env, n_agents * num_test_episodes test envs; the training env took every step
    assert len(made) == 2 + agent.config.num_test_episodes and made[1].steps == 150
    evals: list[gym.Env] = []
    source = EnvSource(PointMass(), eval_env=lambda: evals.append(PointMass()) or evals[-1])
    assert source.test_env(10) is not None and len(evals) == 2  # a probe, then the copy


def test_bad_envs_are_refused() -> None:
    with pytest.raises(EnvError, match="an id, a gymnasium.Env or a function"):
        EnvSource(42)  # type: ignore[arg-type]
    with pytest.raises(EnvError, match="returned int, not a gymnasium.Env"):
        EnvSource(lambda: 3)  # type: ignore[arg-type, return-value]
    with pytest.raises(EnvError, match="other spaces"):
        EnvSource(PointMass(), eval_env="InvertedPendulum-v5")


def test_a_model_is_refused_on_an_env_with_other_spaces(tmp_path, tiny_agent) -> None:
    agent = QCSANE(PointMass(), Config(hidden_sizes=(8, 8)), device="cpu", backend="stacked")
    agent.save(tmp_path / "m.pt")
    with pytest.raises(ModelError, match="trained on PointMass"):
        QCSANE.load(tmp_path / "m.pt", env=gym.make("Pendulum-v1"))
