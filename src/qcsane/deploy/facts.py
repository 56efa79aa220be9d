"""What both exports record besides the math: how often to act, in what dtype, on which observation, and what
to do with invalid input."""

from __future__ import annotations

import json
from typing import Any

from qcsane.envs import control_period
from qcsane.model import Model

INVALID_INPUT = (
    "an observation with any non-finite entry (NaN, inf) has no action: every entry of the action is NaN "
    "(as the ONNX graph gives); a controller must then hold or stop, not act on the encoder's output"
)


def deployment_facts(model: Model) -> dict[str, Any]:
    """What a deploying engineer needs besides the math, for both exports: the control period, the dtype and
    the observation layout."""
    period = control_period(model.env_id)
    return {
        "control_period_s": "unknown" if period is None else period,
        "dtype": "float32",
        "observation_layout": f"the environment's observation vector of {model.spec.obs_dim} entries, in its "
        f"own order and units ({model.env_id}'s documentation names them; the env provides no names)",
        "invalid_input": INVALID_INPUT,
        # JSON text: both formats' metadata hold strings and numbers
        "quantization": json.dumps(model.quantization) if model.quantization else "none: float32 weights",
    }
