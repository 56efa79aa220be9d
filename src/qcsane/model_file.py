"""A saved model's file: its format number, and reading it back (spaces, config, state), checked
against an environment's spaces when one is given. :meth:`qcsane.model.Model.save` writes it; a zoo
entry's model (:mod:`qcsane.rundir.zoo`) is the same format with the training-only parts left out
(``slim``)."""

from __future__ import annotations

import io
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
