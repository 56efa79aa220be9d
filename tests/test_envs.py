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


@pytest.mark.slow
def test_unregistered_wrapped_env_trains_with_its_wrapper(tiny_agent, cpu, tmp_path) -> None:
    env = CountSteps(gym.wrappers.TimeLimit(PointMass(), 40))
    agent = tiny_agent("popsan", env=env)
    assert agent.env_id == "PointMass" and agent.spec.obs_dim == 3
    agent.learn(total_timesteps=300, run_dir=tmp_path / "run", tensorboard=False)
    assert env.steps == 300  # the user's wrapper saw every training step; test episodes ran on copies
    agent.save(tmp_path / "m.pt")
    loaded = QCSANE.load(tmp_path / "m.pt", env=PointMass, runtime=cpu)  # a factory: the class itself
    obs = np.zeros((4, 3))
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], agent.predict(obs, deterministic=True)[0])
    loaded.learn(total_timesteps=150, tensorboard=False)  # and it can go on learning there


def test_nan_from_a_user_wrapper_stops_training_naming_the_step(tiny_agent) -> None:
    env = CountSteps(gym.wrappers.TimeLimit(PointMass(), 40), nan_at=123)
    agent = tiny_agent("popsan", env=env)
    with pytest.raises(TrainingError, match="non-finite observation or reward at step 122"):
        agent.learn(total_timesteps=300, tensorboard=False)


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


# ---------------------------------------------------------------------- ids that name a user's module
TINY_CLI = ["--variant", "sac", "--total-steps", "150", "--steps-per-epoch", "150", "--start-steps", "100"]
TINY_CLI += ["--update-after", "100", "--batch-size", "32", "--hidden-sizes", "16", "16", "--num-test-episodes", "1"]
TINY_CLI += ["--no-progress", "--no-tensorboard", "--backend", "stacked"]


@pytest.mark.slow
def test_a_module_env_id_keeps_its_registered_time_limit(user_envs, tmp_path, capsys) -> None:
    """``module:Name-v0`` imports the module before its time limit is looked up (it registers 37 steps)."""
    from qcsane.cli import main
    from qcsane.envs import episode_limit

    env_id = f"{user_envs}:Drift-v0"
    assert episode_limit(env_id, 1000) == 37 and episode_limit("Reacher", 1000) == 50  # unversioned: the latest
    run = tmp_path / "run"
    assert main(["train", "--env", env_id, "--out", str(run), *TINY_CLI]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(run), "--episodes", "2"]) == 0
    assert "mean length 37" in capsys.readouterr().out


def test_a_module_that_cannot_be_imported_is_a_user_error(tmp_path, capsys) -> None:
    from qcsane.cli import main

    assert main(["train", "--env", "myrobt:MyRobot-v0", "--out", str(tmp_path / "r"), *TINY_CLI]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot import 'myrobt', the module of environment 'myrobt:MyRobot-v0'" in err[0]
    assert main(["train", "--env", "NoSuchEnv-v3", "--out", str(tmp_path / "r"), *TINY_CLI]) == 2
    assert "NoSuchEnv-v3" in capsys.readouterr().err


@pytest.mark.slow
def test_evaluating_a_run_whose_module_is_gone_is_a_user_error(user_envs, tmp_path, monkeypatch, capsys) -> None:
    import sys

    from qcsane.cli import main

    run = tmp_path / "run"
    assert main(["train", "--env", f"{user_envs}:Drift-v0", "--out", str(run), *TINY_CLI]) == 0
    monkeypatch.setattr(sys, "path", [p for p in sys.path if "pyenvs" not in p])
    monkeypatch.delitem(sys.modules, user_envs)
    capsys.readouterr()
    assert main(["evaluate", str(run), "--episodes", "1"]) == 2
    assert f"cannot import {user_envs!r}" in capsys.readouterr().err


def test_predict_answers_in_the_envs_own_units_on_an_asymmetric_box(user_envs, tiny_agent) -> None:
    """Trained on low [-2, 0], high [2, 1]: actions come back inside that box, the rescaled action mapped back."""
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    agent = tiny_agent("sac", env=f"{user_envs}:Asymmetric-v0", epochs=1, max_ep_len=40)
    agent.learn()
    obs = np.random.default_rng(0).standard_normal((256, 2)) * 3
    act, _ = agent.predict(obs, deterministic=True)
    low, high = np.array([-2.0, 0.0]), np.array([2.0, 1.0])
    internal = agent.act_fast(agent.normalizer.normalize(obs), deterministic=True)  # the policy's [-1, 1]
    assert np.all(act >= low) and np.all(act <= high) and act[:, 1].min() >= 0.0
    np.testing.assert_allclose(act, low + (internal + 1) * (high - low) / 2, rtol=1e-6, atol=1e-6)
    # SB3's evaluate_policy drives the raw env, which asserts its box
    env = DummyVecEnv([lambda: gym.make(f"{user_envs}:Asymmetric-v0")])
    evaluate_policy(agent, env, n_eval_episodes=1)


def test_gymnasiums_own_mujoco_deprecation_is_not_printed_but_other_warnings_are(capfd) -> None:
    """HalfCheetah's XML sets settotalmass: MuJoCo would print two lines each time one is made."""
    import mujoco

    from qcsane.envs import make_env

    make_env("HalfCheetah-v5").close()
    make_env("HalfCheetah-v5").close()
    handler = mujoco.get_mju_user_warning()
    assert handler is not None
    handler("a warning about the user's own model")
    err = capfd.readouterr().err
    assert "settotalmass" not in err and "WARNING: a warning about the user's own model" in err
