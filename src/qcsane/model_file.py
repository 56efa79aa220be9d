"""A saved model's file: its format number, and reading it back (spaces, config, state), checked
against an environment's spaces when one is given. :meth:`qcsane.model.Model.save` writes it; a zoo
entry's model (:mod:`qcsane.rundir.zoo`) is the same format with the training-only parts left out
(``slim``)."""

from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from qcsane.config import Config
from qcsane.envs import EnvLike, SpaceSpec, spec_of
from qcsane.errors import CorruptFileError, ModelError
from qcsane.files import unseal
from qcsane.rundir.zoo import resolve_model

MODEL_FORMAT = 1
"""The layout of the state a model file holds; a file of another is refused."""


def read_model(path: str | Path, env: EnvLike | None = None) -> tuple[SpaceSpec, Config, dict[str, Any]]:
    """(spaces, config, state) of a saved model (a file, a run directory or a zoo entry); with ``env``, refuse one
    whose spaces differ."""
    path = resolve_model(path)[0]  # a run directory's best model, or a zoo entry's (checked against its manifest)
    try:
        state = torch.load(io.BytesIO(unseal(path)), map_location="cpu", weights_only=False)
        if state.get("format") != MODEL_FORMAT:
            raise ModelError(f"{path}: unknown model format {state.get('format')!r}")
        config = Config.from_dict(state["config"])
        spec = SpaceSpec.from_dict(state["spec"])
    except (ModelError, CorruptFileError):
        raise
    except Exception as exc:  # truncated, not a torch file, wrong structure
        raise ModelError(f"{path} is not a readable qcsane model: {exc}") from exc
    if env is not None:
        other = spec_of(env)
        if (other.obs_dim, other.act_dim, other.act_high) != (spec.obs_dim, spec.act_dim, spec.act_high):
            raise ModelError(
                f"model {path} was trained on {spec.env_id} (obs {spec.obs_dim}, act {spec.act_dim}); "
                f"{other.env_id} has obs {other.obs_dim}, act {other.act_dim}"
            )
    return spec, config, state


@dataclass(frozen=True)
class Part:
    """One part of a model's saved state: how it is read from a model and put back into one."""

    name: str
    get: Callable[[Any], Any]
    put: Callable[[Any, Any], None]


def _put_log_alpha(model: Any, value: Any) -> None:
    if model.log_alpha is not None:
        with torch.no_grad():
            model.log_alpha.copy_(value)


def _put_optimizer(name: str) -> Callable[[Any, Any], None]:
    def put(model: Any, value: Any) -> None:
        opt = getattr(model, name)
        if opt is not None:
            opt.load_state_dict(value)

    return put


def _put_updates(model: Any, value: Any) -> None:  # after steps_trained: a file from before updates were recorded
    model.updates = value if value is not None else updates_by(model.config, model.steps_trained)


STATE: tuple[Part, ...] = (
    Part("selected", lambda m: m.selected, lambda m, v: setattr(m, "selected", int(v))),
    Part("actor", lambda m: m.actor.state_dict(), lambda m, v: m.actor.load_state_dict(v)),
    Part("critic", lambda m: m.critic.state_dict(), lambda m, v: m.critic.load_state_dict(v)),
    Part("critic_target", lambda m: m.critic_target.state_dict(), lambda m, v: m.critic_target.load_state_dict(v)),
    Part("actor_opt", lambda m: m.actor_opt.state_dict(), _put_optimizer("actor_opt")),
    Part("critic_opt", lambda m: m.critic_opt.state_dict(), _put_optimizer("critic_opt")),
    Part("normalizer", lambda m: m.normalizer.state_dict(), lambda m, v: m.normalizer.load_state_dict(v)),
    Part("log_alpha", lambda m: None if m.log_alpha is None else m.log_alpha.detach().clone(), _put_log_alpha),
    Part("alpha_opt", lambda m: None if m.alpha_opt is None else m.alpha_opt.state_dict(), _put_optimizer("alpha_opt")),
    Part("steps_trained", lambda m: m.steps_trained, lambda m, v: setattr(m, "steps_trained", v)),
    Part("updates", lambda m: m.updates, _put_updates),
)
"""A model's state, enumerated once: :meth:`qcsane.model.Model.model_state` writes these parts and
:meth:`qcsane.model.Model.load_model_state` reads them back, in this order."""


def updates_by(config: Config, steps: int | None) -> int | None:
    """The gradient updates Algorithm 1 has made by step ``steps``: ``update_every`` at each step t < steps
    with t >= update_after and t a multiple of update_every (what files from before ``updates`` say)."""
    if steps is None:
        return None
    every = config.update_every
    rounds = (steps - 1) // every - (-(-config.update_after // every)) + 1 if steps > 0 else 0
    return max(0, rounds) * every
