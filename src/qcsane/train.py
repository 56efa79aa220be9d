"""Algorithm 1 of the paper as the published code runs it, with run directories and resume.

Reproducibility: every training episode is reset with a seed derived from (seed, episode
index), so a checkpoint can rebuild the environment mid-episode exactly by resetting it
with that seed and replaying the episode's actions. Together with the saved RNG states,
buffer and optimisers, a resumed run continues as if it had never stopped.
"""

from __future__ import annotations

import random
import shutil
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from qcsane.buffer import ReplayBuffer
from qcsane.envs import make_env
from qcsane.evaluation import episode_seed, epoch_test_episodes, run_episodes
from qcsane.logger import RunLogger
from qcsane.runio import atomic_write_bytes, atomic_write_json

STATE_FORMAT = 1


class TrainingError(RuntimeError):
    """Training cannot go on (bad environment output, unusable run directory)."""


class Trainer:
    """Runs Algorithm 1 for a :class:`~qcsane.agent.QCSANE` agent, optionally into a run directory."""

    def __init__(
        self,
        agent,
        run_dir: str | Path | None = None,
        progress: bool = False,
        resume: bool = False,
        overwrite: bool = False,
        tensorboard: bool = True,
    ) -> None:
        self.agent, self.config = agent, agent.config
        c = self.config
        self.run_dir = Path(run_dir) if run_dir is not None else None
        if self.run_dir is not None and self.run_dir.exists() and any(self.run_dir.iterdir()) and not resume:
            if not overwrite:
                raise TrainingError(f"run directory {self.run_dir} exists; pass resume or overwrite")
            if not (self.run_dir / "config.json").exists():
                raise TrainingError(f"{self.run_dir} is not empty and not a run directory; refusing to delete it")
            shutil.rmtree(self.run_dir)
        self.env = make_env(agent.env_id, max_episode_steps=c.max_ep_len)
        self.test_envs = [
            make_env(agent.env_id, max_episode_steps=c.max_ep_len) for _ in range(c.n_agents * c.num_test_episodes)
        ]
        self.buffer = ReplayBuffer(
            agent.spec.obs_dim, agent.spec.act_dim, c.replay_size, c.norm_update_every, c.obs_clip
        )
        self.buffer.normalizer = agent.normalizer  # the agent acts with the statistics it learns from
        self.env.action_space.seed(c.seed)
        self.sample_rng = np.random.default_rng(c.seed)
        np.random.seed(c.seed)
        random.seed(c.seed)
        self.t = 0
        self.episode = 0
        self.episode_actions: list[np.ndarray] = []
        self.ep_ret, self.ep_len = 0.0, 0
        self.obs = self.env.reset(seed=episode_seed(c.seed, 0, 0))[0]
        self.rows: list[dict[str, Any]] = []
        # running sums of the current epoch's update statistics (tensors: no device sync per update)
        self.sums: dict[str, Any] = {}
        self.n_updates = 0
        self.train_returns: list[float] = []
        self.best_return = -np.inf
        self.elapsed = 0.0
        self._stop = False
        self.logger = RunLogger(self.run_dir, progress=progress, tensorboard=tensorboard)
        if resume:
            self._load_checkpoint()
        elif self.run_dir is not None:
            atomic_write_json(self.run_dir / "config.json", self._run_info())

    # ------------------------------------------------------------------ main loop
    def run(self, total_steps: int | None = None, callback: Callable[[dict[str, Any]], Any] | None = None) -> None:
        """Train until ``total_steps`` (default epochs * steps_per_epoch) or Ctrl-C (saved, then returns)."""
        c, agent = self.config, self.agent
        total = int(total_steps) if total_steps is not None else c.total_steps
        if total < 1:
            raise ValueError(f"total_steps must be positive, got {total}")
        previous = signal.getsignal(signal.SIGINT)
        in_main = _in_main_thread()
        if in_main:
            signal.signal(signal.SIGINT, self._request_stop)
        start, start_t = time.perf_counter(), self.t
        run_start, base_elapsed = start, self.elapsed
        self.logger.start(total, self.t)
        try:
            while self.t < total and not self._stop:
                t = self.t
                if t <= c.start_steps:
                    action = self.env.action_space.sample()
                else:
                    action = agent.act_fast(agent.normalizer.normalize(self.obs[None]), deterministic=False)[0]
                next_obs, raw_reward, terminated, truncated, _ = self.env.step(action)
                reward = float(raw_reward)
                if not np.all(np.isfinite(next_obs)) or not np.isfinite(reward):
                    raise TrainingError(f"environment returned a non-finite observation or reward at step {t}")
                self.buffer.store(self.obs, action, reward, next_obs, terminated)
                self.episode_actions.append(np.asarray(action, dtype=np.float32))
                self.ep_ret += float(reward)
                self.ep_len += 1
                self.obs = next_obs
                if terminated or truncated:
                    self.train_returns.append(self.ep_ret)
                    self.logger.scalar("train/episode_return", self.ep_ret, t + 1)
                    self._new_episode()
                if t >= c.update_after and t % c.update_every == 0:
                    for _ in range(c.update_every):
                        stats = agent.update(self.buffer.sample(c.batch_size, self.sample_rng))
                        for k, v in stats.items():
                            self.sums[k] = self.sums.get(k, 0.0) + v
                    self.n_updates += c.update_every
                self.t = t + 1
                self.logger.advance(self.t)
                if self.t % c.steps_per_epoch == 0 or self.t == total:
                    now = time.perf_counter()
                    self.elapsed = base_elapsed + now - run_start
                    fps = (self.t - start_t) / max(now - start, 1e-9)
                    row = self._end_epoch(fps)
                    start, start_t = time.perf_counter(), self.t
                    if callback is not None and callback(row) is False:
                        break
            if self._stop and self.run_dir is not None:
                self.elapsed = base_elapsed + time.perf_counter() - run_start
                self.save_checkpoint()
                self.logger.message(f"interrupted at step {self.t}: checkpoint saved in {self.run_dir}")
        finally:
            if in_main:
                signal.signal(signal.SIGINT, previous)
            self.logger.close()

    def _request_stop(self, signum, frame) -> None:
        # Finish the current step (and update round) first: the checkpoint is then consistent.
        if self._stop:
            raise KeyboardInterrupt
        self._stop = True

    def _new_episode(self) -> None:
        self.episode += 1
        self.episode_actions = []
        self.ep_ret, self.ep_len = 0.0, 0
        self.obs = self.env.reset(seed=episode_seed(self.config.seed, 0, self.episode))[0]

    # ------------------------------------------------------------------ epochs
    def _end_epoch(self, fps: float) -> dict[str, Any]:
        c, agent = self.config, self.agent
        sums, n_updates, train_returns = self.sums, self.n_updates, self.train_returns
        self.sums, self.n_updates, self.train_returns = {}, 0, []
        epoch = (self.t - 1) // c.steps_per_epoch
        episodes = epoch_test_episodes(c.n_agents, c.num_test_episodes, c.seed, epoch)
        returns, _ = run_episodes(agent, agent.env_id, episodes, c.max_ep_len, envs=self.test_envs)
        per_agent = returns.reshape(c.n_agents, c.num_test_episodes).mean(1)
        selected = agent.select(per_agent)
        row: dict[str, Any] = {"step": self.t, "epoch": epoch, "time_s": round(self.elapsed, 3), "fps": round(fps, 2)}
        for i, r in enumerate(per_agent):
            row[f"eval_return_agent{i}"] = float(r)
        row["eval_return_selected"] = float(per_agent[selected])
        row["selected_agent"] = selected
        row["train_episode_return"] = float(np.mean(train_returns)) if train_returns else float("nan")
        row["updates"] = n_updates
        for k, v in sums.items():
            row[k] = float(v) / max(n_updates, 1)
        self.rows.append(row)
        improved = row["eval_return_selected"] > self.best_return
        if improved:
            self.best_return = row["eval_return_selected"]
        if self.run_dir is not None:
            agent.save(self.run_dir / "model_last.pt")
            if improved:
                agent.save(self.run_dir / "model_best.pt")
            self.save_checkpoint()
        self.logger.epoch(row)
        return row

    # ------------------------------------------------------------------ checkpoints
    def _run_info(self) -> dict[str, Any]:
        from qcsane import __version__
        from qcsane.logger import git_commit

        return {
            "config": self.config.to_dict(),
            "env": self.agent.spec.to_dict(),
            "qcsane_version": __version__,
            "torch_version": torch.__version__,
            "git_commit": git_commit(),
            "observation_space": str(self.env.observation_space),
            "action_space": str(self.env.action_space),
        }

    def _trainer_state(self) -> dict[str, Any]:
        return {
            "format": STATE_FORMAT,
            "t": self.t,
            "episode": self.episode,
            "episode_actions": np.array(self.episode_actions, dtype=np.float32).reshape(-1, self.agent.spec.act_dim),
            "ep_ret": self.ep_ret,
            "ep_len": self.ep_len,
            "obs": np.asarray(self.obs),
            "rows": self.rows,
            "epoch_sums": {k: float(v) for k, v in self.sums.items()},
            "epoch_updates": self.n_updates,
            "epoch_train_returns": list(self.train_returns),
            "best_return": self.best_return,
            "elapsed": self.elapsed,
            "rng": {
                "torch": torch.get_rng_state(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
                "numpy": np.random.get_state(),
                "python": random.getstate(),
                "sample": self.sample_rng.bit_generator.state,
                "action_space": self.env.action_space.np_random.bit_generator.state,
            },
        }

    def save_checkpoint(self) -> None:
        """Write model, trainer state and buffer into a new folder, then switch the pointer to it."""
        assert self.run_dir is not None
        folder = self.run_dir / f"checkpoint_{self.t:09d}"
        folder.mkdir(parents=True, exist_ok=True)
        self.buffer.save(folder / "buffer.npz")
        import io

        buf = io.BytesIO()
        torch.save({"model": self.agent.model_state(), "trainer": self._trainer_state()}, buf)
        atomic_write_bytes(folder / "state.pt", buf.getvalue())
        atomic_write_json(self.run_dir / "checkpoint.json", {"folder": folder.name, "step": self.t})
        for old in self.run_dir.glob("checkpoint_*"):
            if old.name != folder.name:
                shutil.rmtree(old, ignore_errors=True)

    def _load_checkpoint(self) -> None:
        import json

        assert self.run_dir is not None
        pointer = self.run_dir / "checkpoint.json"
        if not pointer.exists():
            raise TrainingError(f"cannot resume: no checkpoint in {self.run_dir}")
        try:
            folder = self.run_dir / json.loads(pointer.read_text())["folder"]
            state = torch.load(folder / "state.pt", map_location="cpu", weights_only=False)
            self.agent.load_model_state(state["model"])
            self.buffer.load(folder / "buffer.npz")
        except Exception as exc:
            raise TrainingError(f"cannot resume from {self.run_dir}: checkpoint unreadable ({exc})") from exc
        self.buffer.normalizer = self.agent.normalizer
        ts = state["trainer"]
        self.t, self.episode, self.rows = ts["t"], ts["episode"], ts["rows"]
        self.best_return, self.elapsed = ts["best_return"], ts["elapsed"]
        self.sums, self.n_updates = dict(ts["epoch_sums"]), ts["epoch_updates"]
        self.train_returns = list(ts["epoch_train_returns"])
        rng = ts["rng"]
        torch.set_rng_state(rng["torch"])
        if rng["cuda"] is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"])
        np.random.set_state(rng["numpy"])
        random.setstate(rng["python"])
        self.sample_rng.bit_generator.state = rng["sample"]
        # Rebuild the running episode: same reset seed, same actions (MuJoCo is deterministic).
        obs = self.env.reset(seed=episode_seed(self.config.seed, 0, self.episode))[0]
        for a in ts["episode_actions"]:
            obs = self.env.step(a)[0]
        if not np.array_equal(np.asarray(obs), ts["obs"]):
            raise TrainingError(
                "cannot resume: replaying the episode did not reproduce the saved observation "
                "(is the environment deterministic given its reset seed?)"
            )
        self.obs, self.episode_actions = obs, list(ts["episode_actions"])
        self.ep_ret, self.ep_len = ts["ep_ret"], ts["ep_len"]
        self.env.action_space.np_random.bit_generator.state = rng["action_space"]
        self.logger.resume(self.rows, self.t)


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
