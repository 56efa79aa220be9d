"""What a run directory's ``config.json`` records besides the config: the environment's spaces, the runtime,
the versions and commit of the code, and the hardware that decides its rounding (:mod:`qcsane.hardware`)."""

from __future__ import annotations

from typing import Any

import torch

from qcsane import hardware
from qcsane.files import git_commit
from qcsane.model import Model


def run_info(model: Model, env: Any) -> dict[str, Any]:
    """``config.json`` of a run of ``model`` on ``env`` (the process's threads already applied)."""
    from qcsane.version import __version__

    return {
        "config": model.config.to_dict(),
        "env": model.spec.to_dict(),
        "runtime": model.runtime.to_dict(),
        "qcsane_version": __version__,
        "torch_version": torch.__version__,
        "git_commit": git_commit(),
        "hardware": hardware.identity(compiled=model.runtime.backend != "stacked"),
        "observation_space": str(env.observation_space),
        "action_space": str(env.action_space),
    }
