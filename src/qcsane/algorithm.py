"""The algorithm as a user meets it: :class:`QCSANE`, a model bound to an environment and a runtime, with ``learn``.

Stable-Baselines3's shape: ``QCSANE(env, config)``, ``learn``, ``predict``, ``save``,
``QCSANE.load``. It composes the pieces below it: the :class:`~qcsane.model.Model` (the
meaning), its :class:`~qcsane.runtime.Runtime` applied by :func:`~qcsane.accelerate.accelerate`
(the speed), and Algorithm 1 (:class:`~qcsane.train.Trainer`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from qcsane.accelerate import accelerate
from qcsane.config import Config
from qcsane.envs import EnvLike, EnvSource, SpaceSpec, env_source
from qcsane.model import Model
from qcsane.model_file import read_model
from qcsane.runtime import Runtime
from qcsane.train import Trainer


class QCSANE(Model):
    """Soft actor-critic with an ensemble of (spiking) actors and quantile critics, on any Gymnasium env.

    ``env`` is a registered id, an environment instance (trained on as it is, wrappers
    kept; an unregistered class is fine) or a function returning a new environment.
    Test episodes run on fresh copies: from ``eval_env`` when given, else from the id or
    the function, else deep copies of the instance. ``runtime`` (or the ``device`` and
    ``backend`` shortcuts) says where and how the math runs; it is not part of the model.

    >>> agent = QCSANE("InvertedPendulum-v5", Config.preset("qc-sane", seed=0))  # doctest: +SKIP
    >>> agent.learn(total_steps=20_000)                                        # doctest: +SKIP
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
        super().__init__(spec, config, runtime.torch_device())
        accelerate(self, runtime)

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
        total_steps: int | None = None,
        callback: Callable[[dict[str, Any]], Any] | None = None,
        run_dir: str | Path | None = None,
        progress: bool = False,
        reset_num_timesteps: bool = False,
        *,
        until: int | None = None,
        **kwargs: Any,
    ) -> QCSANE:
        """Run Algorithm 1 (:mod:`qcsane.train`) for ``total_steps`` more steps (default: the config's budget).

        As Stable-Baselines3's ``learn``: a second call continues the first (step counter, replay
        buffer, normaliser, optimisers, random streams, best return, epoch numbering, callback steps),
        so ``learn(N)`` twice is ``learn(2N)``; ``reset_num_timesteps=True`` starts a fresh run
        (new buffer, step 0) from the current weights. ``until`` trains to that step instead of
        ``total_steps`` more (what ``qcsane train --total-steps`` does). ``callback(row)`` gets
        every epoch's metrics row; returning False stops training. ``kwargs`` go to a new
        :class:`~qcsane.train.Trainer` (resume, overwrite, tensorboard, snapshots, stop), which
        also starts anew, as does another ``run_dir``.
        """
        trainer = self._trainer_for(run_dir, progress, reset_num_timesteps, kwargs)
        if until is None:
            until = trainer.t + (int(total_steps) if total_steps is not None else self.config.total_steps)
        trainer.run(until, callback)
        return self

    @property
    def trainer(self) -> Trainer | None:
        """The trainer of the last :meth:`learn` (its step, rows, best return, stop signal); None before one."""
        return getattr(self, "_trainer", None)

    def _trainer_for(self, run_dir: str | Path | None, progress: bool, reset: bool, kwargs: dict[str, Any]) -> Trainer:
        """The trainer of the previous learn() when this one continues it, else a new one."""
        kept: Trainer | None = getattr(self, "_trainer", None)
        same_dir = run_dir is None or (kept is not None and kept.run_dir == Path(run_dir))
        if kept is not None and not reset and not kwargs and same_dir:
            kept.logger.progress_enabled = progress
            return kept
        env = self.env_source if self.env_source is not None else self.env_id
        self._trainer = Trainer(self, env, run_dir=run_dir, progress=progress, **kwargs)
        return self._trainer
