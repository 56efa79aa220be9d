"""The algorithm as a user meets it: :class:`QCSANE`, a model bound to an environment and a runtime, with ``learn``.

Stable-Baselines3's shape: ``QCSANE(env, config)``, ``learn``, ``predict``, ``save``,
``QCSANE.load``. It composes the pieces below it: the :class:`~qcsane.model.Model` (the
meaning) built with its :class:`~qcsane.runtime.Runtime` (the speed: :mod:`qcsane.accelerate`),
and Algorithm 1 (:class:`~qcsane.train.Trainer`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from qcsane.callbacks import sb3_callback
from qcsane.config import Config
from qcsane.envs import EnvLike, EnvSource, SpaceSpec, env_source
from qcsane.errors import TrainingError
from qcsane.model import Model
from qcsane.model_file import read_model
from qcsane.runtime import Runtime
from qcsane.signals import StopFlag
from qcsane.train import Trainer


class QCSANE(Model):
    """Soft actor-critic with an ensemble of (spiking) actors and quantile critics, on any Gymnasium env.

    ``env`` is a registered id, an environment instance (trained on as it is, wrappers
    kept; an unregistered class is fine) or a function returning a new environment.
    Test episodes run on fresh copies: from ``eval_env`` when given, else from the id or
    the function, else deep copies of the instance. ``runtime`` (or the ``device`` and
    ``backend`` shortcuts) says where and how the math runs; it is not part of the model.

    >>> agent = QCSANE("InvertedPendulum-v5", Config.preset("qc-sane", seed=0))  # doctest: +SKIP
    >>> agent.learn(total_timesteps=20_000)                                      # doctest: +SKIP
    >>> action, _ = agent.predict(obs, deterministic=True)                      # doctest: +SKIP
    """

    def __init__(
        self,
        env: EnvLike | EnvSource | SpaceSpec,
        config: Config | None = None,
        runtime: Runtime | None = None,
        *,
        eval_env: EnvLike | None = None,
        device: str | None = None,
        backend: str | None = None,
    ) -> None:
        self.env_source: EnvSource | None = None
        if isinstance(env, SpaceSpec):
            spec = env
        else:
            self.env_source = EnvSource(env, eval_env) if not isinstance(env, EnvSource) else env
            spec = self.env_source.spec
        runtime = (runtime or Runtime()).replace(device=device, backend=backend)
        super().__init__(spec, config, runtime.torch_device(), runtime)

    @classmethod
    def load(  # type: ignore[override]
        cls,
        path: str | Path,
        device: str | None = None,
        env: EnvLike | None = None,
        runtime: Runtime | None = None,
    ) -> QCSANE:
        """Load a saved model (:meth:`Model.load`) with a runtime; ``env`` also becomes the environment it learns on."""
        spec, config, state = read_model(path, env)
        model = cls(spec, config, (runtime or Runtime()).replace(device=device))
        model.load_model_state(state)
        if env is not None:
            model.env_source = env_source(env)
        return model

    def learn(
        self,
        total_timesteps: int | None = None,
        callback: Any = None,
        *,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        run_dir: str | Path | None = None,
        tensorboard: bool = True,
        snapshots: bool = False,
        stop: StopFlag | None = None,
        resume: bool = False,
        overwrite: bool = False,
        seed_globals: bool = False,
    ) -> QCSANE:
        """Run Algorithm 1 (:mod:`qcsane.train`) for ``total_timesteps`` environment steps (default: the config's
        budget, ``Config.total_steps``), as Stable-Baselines3's ``OffPolicyAlgorithm.learn``.

        ``reset_num_timesteps`` means what it means in SB3, with its default (True): a call that resets starts
        a new run at step 0 (episode 0, new metrics rows, random exploration for ``start_steps`` again) from
        the current weights, with the replay buffer kept; ``reset_num_timesteps=False`` continues the previous
        call exactly (step counter, buffer, normaliser, optimisers, random streams, the running episode, the
        epoch's progress, best return), for any N: ``learn(150)``, ``learn(250)``, ``learn(600)`` (each but the
        first with ``reset_num_timesteps=False``) is ``learn(1000)``. Test rounds come at epoch ends only.

        ``callback``: ``callback(row)`` gets every epoch's metrics row, or an SB3 ``BaseCallback`` (or a list
        of them) gets SB3's per-step calls (``_on_step`` with ``self.locals``; ``self.model`` is this agent,
        with ``num_timesteps`` and ``get_env()``); either returning False stops training. ``tensorboard``,
        ``snapshots``, ``stop`` and ``progress_bar`` may change between calls; ``run_dir``, ``resume``,
        ``overwrite`` and ``seed_globals`` (:class:`~qcsane.train.Trainer`) start a run and are refused on a
        call that continues one.
        """
        kept: Trainer | None = getattr(self, "_trainer", None)
        if kept is not None and not reset_num_timesteps:
            trainer = self._continuing(kept, run_dir, resume, overwrite, seed_globals)
            trainer.logger.progress_enabled = progress_bar
            trainer.logger.tensorboard, trainer.snapshots, trainer.stop_event = tensorboard, snapshots, stop
        else:
            if kept is not None and run_dir is not None and kept.run_dir == Path(run_dir) and not overwrite:
                raise TrainingError(
                    f"learn(reset_num_timesteps=True) starts a new run, and {run_dir} holds the previous one: "
                    "continue it with reset_num_timesteps=False, or give the new run another run_dir"
                )
            env = self.env_source if self.env_source is not None else self.env_id
            trainer = Trainer(
                self,
                env,
                run_dir=run_dir,
                progress=progress_bar,
                resume=resume,
                overwrite=overwrite,
                tensorboard=tensorboard,
                snapshots=snapshots,
                stop=stop,
                seed_globals=seed_globals,
                buffer=kept.buffer if kept is not None else None,  # SB3 keeps the buffer on a reset
            )
            if kept is not None:
                trainer.continue_streams(kept)
            self._trainer = trainer
        steps = int(total_timesteps) if total_timesteps is not None else self.config.total_steps
        if steps < 1:
            raise TrainingError(f"total_timesteps must be at least 1, got {steps}")
        with sb3_callback(callback, self, trainer.t + steps) as (rows, on_step):
            trainer.run(trainer.t + steps, rows, on_step)
        return self

    def run(self, total_steps: int | None = None, run_dir: str | Path | None = None, **options: Any) -> Trainer:
        """Train a run until it has taken ``total_steps`` steps (default ``Config.total_steps``), and return its
        trainer: the quantity ``qcsane train --total-steps`` and config.json's ``total_steps`` name, counted from
        the run's step 0, so a run resumed from its checkpoint (``resume=True``) trains the steps it lacks.

        What the command line and sweeps call; ``options`` go to :class:`~qcsane.train.Trainer` (resume,
        overwrite, keep, tensorboard, snapshots, stop, progress, seed_globals). A later :meth:`learn` with
        ``reset_num_timesteps=False`` continues this run.
        """
        env = self.env_source if self.env_source is not None else self.env_id
        self._trainer = trainer = Trainer(self, env, run_dir=run_dir, **options)
        trainer.run(total_steps)
        return trainer

    @staticmethod
    def _continuing(kept: Trainer, run_dir: str | Path | None, resume: bool, overwrite: bool, seeds: bool) -> Trainer:
        """The previous learn()'s trainer, or why a setting given to this call cannot continue it."""
        refused = [name for name, given in (("resume", resume), ("overwrite", overwrite)) if given]
        if seeds != kept.seed_globals:
            refused.append("seed_globals")
        if run_dir is not None and (kept.run_dir is None or Path(run_dir) != kept.run_dir):
            refused.append("run_dir")
        if refused:
            raise TrainingError(
                f"learn(reset_num_timesteps=False) continues the previous run ({kept.run_dir or 'in memory'}, "
                f"step {kept.t}); {', '.join(refused)} would start another: pass reset_num_timesteps=True for that"
            )
        return kept

    @property
    def trainer(self) -> Trainer | None:
        """The trainer of the last :meth:`learn` (its step, rows, best return, stop signal); None before one."""
        return getattr(self, "_trainer", None)

    @property
    def num_timesteps(self) -> int:
        """Environment steps of the current run (SB3's counter: a ``reset_num_timesteps=True`` call restarts it)."""
        trainer = self.trainer
        return trainer.t if trainer is not None else 0

    def get_env(self) -> Any:
        """The environment the current run trains on (SB3's ``get_env``; a Gymnasium env, not a VecEnv), or None."""
        trainer = self.trainer
        return trainer.env if trainer is not None else None
