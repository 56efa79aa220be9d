"""The non-spiking math, defined once: SELU, the log-std bounds and the squashed Gaussian policy."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

# torch.nn.SELU's constants (Klambauer et al. 2017)
SELU_ALPHA = 1.6732632423543772848170429916717
SELU_SCALE = 1.0507009873554804934193349852946

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
"""The actor's log standard deviation is clamped to this range (published)."""


def selu_np(x: np.ndarray) -> np.ndarray:
    """SELU for NumPy arrays (torch's definition)."""
    return SELU_SCALE * np.where(x > 0, x, SELU_ALPHA * np.expm1(np.minimum(x, 0)))


def relu_np(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0)


NUMPY_ACTIVATIONS = {"selu": selu_np, "relu": relu_np}


def squashed_gaussian(
    mu: Tensor,
    log_std: Tensor,
    eps: Tensor | None,
    act_limit: float | Tensor,
    deterministic: bool,
    with_logprob: bool,
) -> tuple[Tensor, Tensor | None]:
    """tanh-squashed Gaussian sample a = act_limit tanh(mu + std eps) and its log-probability."""
    log_std = torch.clamp(log_std, LOG_STD_MIN, LOG_STD_MAX)
    std = torch.exp(log_std)
    if deterministic:
        u = mu
    else:
        u = mu + std * (torch.randn_like(mu) if eps is None else eps)
    logp = None
    if with_logprob:
        # torch.distributions.Normal.log_prob, written out so the rounding matches the published code
        logp = (-((u - mu) ** 2) / (2 * std**2) - torch.log(std) - math.log(math.sqrt(2 * math.pi))).sum(-1)
        logp = logp - (2 * (math.log(2) - u - F.softplus(-2 * u))).sum(-1)
    return act_limit * torch.tanh(u), logp
