"""Environments a test names as ``qcsane_test_envs:Name-v0`` (this folder on PYTHONPATH), as users name theirs.

Importing the module registers them, the way Gymnasium imports a user's package for an id
of the form ``package:EnvName-v0``. ``Drift-v0`` registers a time limit of 37 steps, which
must be what training and evaluation use. ``Fragile-v0`` is Drift that fails on purpose,
for the crash tests: with ``QCSANE_TEST_FAULT=raise`` (or ``kill``, or ``sigint``) and
``QCSANE_TEST_FAULT_SEED=N``, the training environment of the run with seed N raises (or
SIGKILLs its own process, or sends it a SIGINT) at its ``QCSANE_TEST_FAULT_STEP``-th step (default 30), once
per marker file ``QCSANE_TEST_FAULT_ONCE`` when that is set (the retry then succeeds).
``QCSANE_TEST_STEP_SLEEP=S`` makes every step of these environments take S seconds longer, so
that a test can interrupt a short run mid-way without training a long one.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import register

from qcsane.seeds import SeedStream, derive_seed


class Drift(gym.Env):
    """A point on a line: obs (x, v); the action pushes it; reward -|x|; it never terminates."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.v = float(self.np_random.uniform(-1, 1)), 0.0
        return np.array([self.x, self.v]), {}

    def step(self, action):
        if os.environ.get("QCSANE_TEST_STEP_SLEEP"):
            time.sleep(float(os.environ["QCSANE_TEST_STEP_SLEEP"]))
        self.v = 0.9 * self.v + 0.1 * float(np.asarray(action).ravel()[0])
        self.x += self.v
        return np.array([self.x, self.v]), -abs(self.x), False, False, {}


class Asymmetric(Drift):
    """Drift with a second, unused action dimension and an asymmetric box: low [-2, 0], high [2, 1]."""

    action_space = gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32))

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        assert np.all(action >= self.action_space.low - 1e-6) and np.all(action <= self.action_space.high + 1e-6)
        return super().step(action[:1] / 2.0)


class Fragile(Drift):
    """Drift whose training environment fails on purpose (see the module's docstring)."""

    def reset(self, *, seed=None, options=None):
        fault_seed = os.environ.get("QCSANE_TEST_FAULT_SEED")
        if seed is not None and fault_seed is not None and os.environ.get("QCSANE_TEST_FAULT"):
            self.armed = seed == derive_seed(int(fault_seed), SeedStream.TRAIN_EPISODE, 0)
            self.steps = 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        self.steps = getattr(self, "steps", 0) + 1
        if getattr(self, "armed", False) and self.steps == int(os.environ.get("QCSANE_TEST_FAULT_STEP", "30")):
            once = os.environ.get("QCSANE_TEST_FAULT_ONCE")
            if once is None or not Path(once).exists():
                if once is not None:
                    Path(once).touch()
                if os.environ.get("QCSANE_TEST_FAULT") == "kill":
                    os.kill(os.getpid(), signal.SIGKILL)
                if os.environ.get("QCSANE_TEST_FAULT") == "sigint":  # what Ctrl-C at a terminal delivers
                    signal.raise_signal(signal.SIGINT)
                    return super().step(action)
                raise RuntimeError("Fragile-v0: injected environment failure")
        return super().step(action)


register("Drift-v0", entry_point=Drift, max_episode_steps=37)
register("Asymmetric-v0", entry_point=Asymmetric, max_episode_steps=40)
register("Fragile-v0", entry_point=Fragile, max_episode_steps=50)
