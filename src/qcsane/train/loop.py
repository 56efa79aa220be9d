"""Algorithm 1 of the paper as the published code runs it, into an optional run directory.

Per environment step t: act (uniformly random for t <= start_steps, else the selected
agent's sampled action), store (s, a, r, s', d) with d the terminal flag alone (a
time-limit truncation is not a terminal, and, as in the published loop, neither is a
termination on the episode's max_ep_len-th step), and from t >= update_after every update_every
steps run update_every updates. After every steps_per_epoch steps: test every agent
(batched deterministic episodes), follow the winner (select), log, save.

The budget is a step count, whatever it is: a run told to stop at step N stops there, inside an
epoch or at its end. Test rounds come at the end of every epoch and nowhere else, so a run stopped
at step 150 of a 1,000-step epoch and continued to 1,000 is the run that went to 1,000 at once.

Reproducibility: every training episode is reset with a seed derived from (seed, episode
index) (:class:`~qcsane.seeds.SeedStream`), so a checkpoint can rebuild the environment
mid-episode exactly by resetting it with that seed and replaying the episode's actions
(:mod:`qcsane.train.checkpoint`).
"""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from qcsane.buffer import ReplayBuffer
from qcsane.callbacks import step_locals
from qcsane.envs import EnvLike, EnvSource, checked_observation, env_source
from qcsane.errors import Aborted, TrainingError
from qcsane.files import atomic_write_json
from qcsane.model import Model
from qcsane.rundir.layout import CONFIG, MODEL_BEST, MODEL_LAST, clear, has_files, latest, snapshot_name
from qcsane.rundir.lock import LEASE_NAME, LOCK_NAME, RunLock
from qcsane.runtime import oversubscription
from qcsane.seeds import SeedStream, derive_seed
from qcsane.signals import STOP_SIGNALS, StopFlag, in_main_thread
from qcsane.train import checkpoint, epoch, provenance, rng
from qcsane.train.logger import RunLogger
from qcsane.train.state import TrainerState

_SAID = {"crowded": False}
"""The notices a process gives once, whatever the number of trainers it makes."""


class Trainer:
    """Runs Algorithm 1 for a :class:`~qcsane.model.Model`, optionally into a run directory.

    ``env`` (an id, instance, factory or :class:`~qcsane.envs.EnvSource`; default: the
    model's environment id) gives the training environment and the test episodes'.
    ``keep`` names files of the run directory that belong to the caller (a sweep's
    ``trial.json``): they do not make the directory a run, and overwrite keeps them.
    ``snapshots`` keeps every epoch's model as ``models/model_<step>.pt`` (to compare models
    of several runs at matched quality later); by default only the best and the last are kept.
    ``stop``: an event another thread sets to stop the run as Ctrl-C does (at the end of the
    current step and update round, with a checkpoint), e.g. Ray Tune stopping a trial.
    ``seed_globals`` also seeds (and checkpoints) Python's ``random`` and NumPy's global stream, for an
    environment that draws from them; the run's own streams are generators and torch's either way.
    ``buffer``: a replay buffer to go on filling (``learn(reset_num_timesteps=True)`` keeps it, as SB3 does).
    """

    def __init__(
        self,
        model: Model,
        env: EnvLike | EnvSource | None = None,
        run_dir: str | Path | None = None,
        progress: bool = False,
        resume: bool = False,
        overwrite: bool = False,
        tensorboard: bool = True,
        keep: tuple[str, ...] = (),
        snapshots: bool = False,
        stop: StopFlag | None = None,
        seed_globals: bool = False,
        buffer: ReplayBuffer | None = None,
    ) -> None:
        self.model, self.config = model, model.config
        self.snapshots, self.seed_globals = snapshots, seed_globals
        self.stop_event = stop
        self.run_dir = Path(run_dir) if run_dir is not None else None
        # held from here until run() ends (or close()): no second writer, not even --overwrite
        self.lock = RunLock(self.run_dir) if self.run_dir is not None else None
        keep = (LOCK_NAME, LEASE_NAME, *keep)
        if self.run_dir is not None and has_files(self.run_dir, keep) and not resume:
            if not overwrite:
                raise TrainingError(
                    f"run directory {self.run_dir} exists; continue it (resume=True) or replace it (overwrite=True)"
                )
            if not (self.run_dir / CONFIG).exists():
                raise TrainingError(f"{self.run_dir} is not empty and not a run directory; refusing to delete it")
        if self.lock is not None:
            self.lock.acquire()
            if overwrite and not resume:
                clear(self.lock.run_dir, keep)
        try:
            self._setup(env, progress, resume, tensorboard, buffer)
        except BaseException:
            self.close()
            raise

    def _setup(
        self,
        env: EnvLike | EnvSource | None,
        progress: bool,
        resume: bool,
        tensorboard: bool,
        buffer: ReplayBuffer | None,
    ) -> None:
        c, model = self.config, self.model
        self.source = env_source(env if env is not None else model.env_id)
        self.env = self.source.train_env(c.max_ep_len)
        self.test_envs = [self.source.test_env(c.max_ep_len) for _ in range(c.n_agents * c.num_test_episodes)]
        # the model's normaliser: the selected agent acts with the statistics it learns from
        self.buffer = buffer or ReplayBuffer(model.spec.obs_dim, model.spec.act_dim, c.replay_size, model.normalizer)
        # The run's threads, and its generators seeded from the config (torch's continues the stream the
        # model's initialisation drew from; a resume restores all). The process's global streams are not the
        # run's unless asked: a library that reseeds them changes its user's program.
        model.runtime.apply_threads()
        if model.init_rng_state is not None:
            torch.set_rng_state(model.init_rng_state)
            if torch.cuda.is_available():
                torch.cuda.manual_seed_all(c.seed)
            model.init_rng_state = None  # once: a second learn() continues where the first left off
        self.env.action_space.seed(c.seed)
        self.sample_rng = np.random.default_rng(c.seed)
        if self.seed_globals:
            rng.seed_globals(c.seed)
        # the run's progress, as one record (a resume restores it whole; sums hold tensors: no device sync)
        self.state = TrainerState()
        self.state.obs = self._reset(0)
        self.saved_at = -1  # the step of the last checkpoint this trainer wrote or resumed from
        self._owned: set[str] = set()  # the checkpoint folder it wrote or resumed from: the only one it may delete
        self._rng: dict[str, Any] | None = None  # the random streams when the last run() returned
        self._stop = False
        self._saving = False  # a checkpoint is being written: a second signal waits for it
        self.stop_signal: int | None = None
        """The signal (SIGINT or SIGTERM) that stopped the last run(), None when none did."""
        self.logger = RunLogger(self.run_dir, progress=progress, tensorboard=tensorboard, guard=self._guard)
        if resume:
            assert self.run_dir is not None
            restored = checkpoint.load(self.run_dir, self.config)
            checkpoint.remove_orphans(self.run_dir, self._guard)  # what a crashed writer left, under our lease
            self._owned = {restored.folder}
            self._restore(restored)
        elif self.run_dir is not None:
            atomic_write_json(self.run_dir / CONFIG, self.run_info(), self._guard)

    # ------------------------------------------------------------------ main loop
    def run(
        self,
        total_steps: int | None = None,
        callback: Callable[[dict[str, Any]], Any] | None = None,
        on_step: Callable[[dict[str, Any]], Any] | None = None,
    ) -> None:
        """Train until the run has taken ``total_steps`` steps (default: the config's, epochs * steps_per_epoch),
        Ctrl-C or SIGTERM (saved, then returns), or a callback's False.

        ``total_steps`` is the quantity ``Config.total_steps``, ``qcsane train --total-steps`` and config.json's
        ``total_steps`` name: the run's length in environment steps, counted from its step 0. ``callback(row)``
        gets every epoch's metrics row, ``on_step(locals)`` every step's transition (SB3's callback locals);
        either returning False stops the run there (with a checkpoint, in a run directory).
        """
        c, model = self.config, self.model
        total = int(total_steps) if total_steps is not None else c.total_steps
        if total < 1:
            raise TrainingError(f"total_steps must be positive, got {total}")
        last = int(self.state.rows[-1]["step"]) if self.state.rows else 0
        if last == self.state.t and self.state.t % c.steps_per_epoch and total > self.state.t:
            raise TrainingError(  # only an older qcsane tested where a budget ended inside an epoch
                f"this run tested at step {self.state.t}, inside an epoch (where its budget ended: older qcsane did); "
                f"a run to {total} steps would not have tested there, so it cannot continue exactly: start a new run"
            )
        # Ctrl-C and SIGTERM (kill, Slurm preemption, docker stop) both stop after the current step
        previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}
        self.stop_signal = None
        in_main = in_main_thread()
        if in_main:
            for s in STOP_SIGNALS:
                signal.signal(s, self._request_stop)
        if self.lock is not None:
            self.lock.acquire()  # again, if run() is called a second time
        if self._rng is not None:  # a second run(): every random stream goes on where the first left it
            rng.restore(self._rng, self.sample_rng, self.env.action_space)
        self._record_budget(total)
        start, start_t = time.perf_counter(), self.state.t
        run_start, base_elapsed = start, self.state.elapsed
        self.logger.start(total, self.state.t, c.start_steps)
        crowded = oversubscription(torch.get_num_threads()) if model.device.type == "cpu" else None
        if crowded is not None and not _SAID["crowded"]:
            _SAID["crowded"] = True  # once per process
            self.logger.notice(crowded)
        stopped = False
        try:
            while self.state.t < total and not self._stop:
                if self.stop_event is not None and self.stop_event.is_set():
                    self._stop = True
                    break
                t = self.state.t
                if t <= c.start_steps:
                    action = self.env.action_space.sample()
                else:
                    action = model.act_fast(model.normalizer.normalize(self.state.obs[None]), deterministic=False)[0]
                    if not np.all(np.isfinite(action)):  # before the simulator: MuJoCo would only print a warning
                        raise TrainingError(f"the policy returned a non-finite action at step {t + 1}: {action}")
                next_obs, raw_reward, terminated, truncated, _ = self.env.step(action)
                reward = float(raw_reward)
                next_obs = checked_observation(next_obs, model.spec, f"at step {t + 1}")
                self._check_finite(next_obs, reward, t)
                # As the published loop: the step that reaches max_ep_len is never a terminal (d = 0),
                # even when the environment also terminates there.
                self.buffer.store(
                    self.state.obs, action, reward, next_obs, terminated and self.state.ep_len + 1 != c.max_ep_len
                )
                self.state.episode_actions.append(np.asarray(action, dtype=np.float32))
                self.state.ep_ret += float(reward)
                self.state.ep_len += 1
                self.state.obs = next_obs
                if terminated or truncated:
                    self.state.train_returns.append(self.state.ep_ret)
                    self.logger.scalar("train/episode_return", self.state.ep_ret, t + 1)
                    self._new_episode()
                if t >= c.update_after and t % c.update_every == 0:
                    compiling = self.logger.announce_compile(model)
                    for _ in range(c.update_every):
                        began = time.perf_counter()
                        stats = model.update(self.buffer.sample(c.batch_size, self.sample_rng))
                        if compiling:  # the first update compiled the whole update: its time is no rate
                            self.logger.compiled(time.perf_counter() - began)
                            compiling = False
                        for k, v in stats.items():
                            self.state.sums[k] = self.state.sums.get(k, 0.0) + v
                    self.state.n_updates += c.update_every
                    model.updates = (model.updates or 0) + c.update_every
                self.state.t = t + 1
                model.steps_trained = self.state.t
                self.logger.advance(self.state.t)
                if (
                    on_step is not None
                    and on_step(step_locals(action, reward, next_obs, terminated, truncated)) is False
                ):
                    stopped = True
                if self.state.t % c.steps_per_epoch == 0:
                    now = time.perf_counter()
                    self.state.elapsed = base_elapsed + now - run_start
                    fps = (self.state.t - start_t) / max(now - start, 1e-9)
                    row = self._end_epoch(fps)
                    start, start_t = time.perf_counter(), self.state.t
                    if callback is not None and callback(row) is False:
                        stopped = True
                if stopped:
                    break
            if self.run_dir is not None and self.saved_at != self.state.t:  # else the epoch's checkpoint holds it
                # stopped inside an epoch (budget, signal, callback): a later run continues exactly from here
                self.state.elapsed = base_elapsed + time.perf_counter() - run_start
                if not self._stop:  # the budget's or a callback's stop: the last model is this one
                    self._guard()
                    model.save(self.run_dir / MODEL_LAST, self._guard)
                self._save_checkpoint()
            if self._stop and self.run_dir is not None:
                self.logger.message(f"interrupted at step {self.state.t}: checkpoint saved in {self.run_dir}")
        finally:
            # what the process does between two runs is not the run's
            self._rng = rng.capture(self.sample_rng, self.env.action_space, self.seed_globals)
            if in_main:
                for s, handler in previous.items():
                    signal.signal(s, handler)
            self.logger.close()
            self.close()

    def _record_budget(self, total: int) -> None:
        """config.json says how many steps the run is to last (what ``qcsane info`` shows)."""
        if self.run_dir is None or not (self.run_dir / CONFIG).exists():
            return
        info = json.loads((self.run_dir / CONFIG).read_text())
        if info.get("total_steps") != total:
            atomic_write_json(self.run_dir / CONFIG, {**info, "total_steps": total}, self._guard)

    def close(self) -> None:
        """Release the run directory (run() does this when it returns)."""
        if self.lock is not None:
            self.lock.release()

    def _request_stop(self, signum, frame) -> None:
        # Finish the current step (and update round) first: the checkpoint is then consistent. A second signal
        # aborts at once, except while a checkpoint is being written (seconds at most): that one is let finish.
        if not self._stop:
            self._stop, self.stop_signal = True, signum
            return
        if self._saving:
            return
        last = latest(self.run_dir) if self.run_dir is not None else None
        raise Aborted.during(self.state.t + 1, self.run_dir, None if last is None else last.step)

    def _reset(self, episode: int) -> np.ndarray:
        """Reset the training env for episode ``episode`` (its seed is a function of it alone)."""
        obs = self.env.reset(seed=derive_seed(self.config.seed, SeedStream.TRAIN_EPISODE, episode))[0]
        obs = checked_observation(obs, self.model.spec, f"at reset (step {self.state.t})")
        self._check_finite(obs, 0.0, self.state.t)
        return obs

    @staticmethod
    def _check_finite(obs: Any, reward: float, step: int) -> None:
        # before the transition is stored: a NaN must not reach the buffer or the normaliser
        if not np.all(np.isfinite(obs)) or not np.isfinite(reward):
            raise TrainingError(f"environment returned a non-finite observation or reward at step {step}")

    def _new_episode(self) -> None:
        self.state.episode += 1
        self.state.episode_actions = []
        self.state.ep_ret, self.state.ep_len = 0.0, 0
        self.state.obs = self._reset(self.state.episode)

    # ------------------------------------------------------------------ epochs
    def _end_epoch(self, fps: float) -> dict[str, Any]:
        model = self.model
        row = epoch.run_test_round(model, self.source, self.test_envs, self.buffer, self.state, fps)
        self.state.rows.append(row)
        # the best model is chosen among models with gradient updates: never the untrained network by accident
        improved = bool(model.updates) and row["eval_return_selected"] > self.state.best_return
        if improved:
            self.state.best_return = row["eval_return_selected"]
        # metrics and models first, the checkpoint last: a crash in between resumes from the previous
        # checkpoint, which rewrites metrics.csv from its own rows and redoes this epoch. The lease is
        # checked before every write (the logger checks its own): a holder that lost it writes nothing.
        self.logger.epoch(row)
        if self.run_dir is not None:
            for name, wanted in (
                (MODEL_LAST, True),
                (MODEL_BEST, improved),
                (snapshot_name(self.state.t), self.snapshots),
            ):
                if wanted:
                    self._guard()
                    model.save(self.run_dir / name, self._guard)
            self._save_checkpoint()
        return row

    @property
    def t(self) -> int:
        """Environment steps taken (``state.t``)."""
        return self.state.t

    @property
    def rows(self) -> list[dict[str, Any]]:
        """Every finished epoch's metrics row (``state.rows``)."""
        return self.state.rows

    @property
    def best_return(self) -> float:
        """The best selected-agent test return among models with updates (``state.best_return``)."""
        return self.state.best_return

    def _guard(self) -> None:
        if self.lock is not None:
            self.lock.check()

    def _save_checkpoint(self) -> None:
        assert self.run_dir is not None
        self.logger.sync()  # the TensorBoard events up to this step are on disk before the checkpoint is
        self._guard()
        self.state.rng = rng.capture(self.sample_rng, self.env.action_space, self.seed_globals)
        model, spec = self.model, self.model.spec
        checkpoint.save(
            self.run_dir,
            self.state,
            model.model_state(),
            self.buffer,
            self.config,
            spec.act_dim,
            self._guard,
            self._owned,
        )
        self.saved_at = self.state.t

    def _restore(self, restored: checkpoint.Restored) -> None:
        """Continue from a checkpoint: the model, the buffer, the state, every random stream, and the running
        episode rebuilt by resetting with its seed and replaying its actions (MuJoCo is deterministic)."""
        try:
            self.model.load_model_state(restored.model_state)
            self.buffer.load(restored.buffer)
        except Exception as exc:
            raise TrainingError(f"cannot resume from {self.run_dir}: checkpoint unreadable ({exc})") from exc
        saved = restored.state
        assert saved.rng is not None
        rng.restore(saved.rng, self.sample_rng, self.env.action_space)
        obs = self.env.reset(seed=derive_seed(self.config.seed, SeedStream.TRAIN_EPISODE, saved.episode))[0]
        for a in saved.episode_actions:
            obs = self.env.step(a)[0]
        if not np.array_equal(np.asarray(obs), saved.obs):
            raise TrainingError(
                "cannot resume: replaying the episode did not reproduce the saved observation "
                "(is the environment deterministic given its reset seed?)"
            )
        saved.obs = obs
        self.env.action_space.np_random.bit_generator.state = saved.rng["action_space"]  # after the replay
        self.state = saved
        self.saved_at = saved.t
        self.logger.resume(saved.rows, saved.t)

    def continue_streams(self, other: Trainer) -> None:
        """Draw on from where ``other``'s random streams stopped (a run started anew on a trained model)."""
        self._rng = other._rng

    def run_info(self) -> dict[str, Any]:
        """What ``config.json`` records: the config, the environment's spaces, the runtime, the hardware and
        provenance (:func:`qcsane.train.provenance.run_info`)."""
        return provenance.run_info(self.model, self.env)
