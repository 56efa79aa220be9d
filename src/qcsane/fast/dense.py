"""Hidden layers of the stacked MLPs (critics, log-std nets): product, then bias + activation fused.

``dense_layer`` computes act(x W^T + b) for every member: one batched product, then one
kernel for bias and activation, and a hand-written backward whose elementwise part
(activation derivative, bias gradient) is again one kernel. The activation's derivative
is taken from its output, which is all the backward keeps.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from qcsane.fast.kernels import Kernel, kernel
from qcsane.fast.mode import EAGER, Mode
from qcsane.functional import SELU_ALPHA, SELU_SCALE


@kernel
def bias_selu(pre: Tensor, bias: Tensor) -> Tensor:
    """selu(pre + b) for pre [members, M, out], bias [members, out]."""
    return F.selu(pre + bias.unsqueeze(1))


@kernel
def bias_relu(pre: Tensor, bias: Tensor) -> Tensor:
    """relu(pre + b)."""
    return F.relu(pre + bias.unsqueeze(1))


@kernel
def bias_selu_backward(grad: Tensor, out: Tensor) -> tuple[Tensor, Tensor]:
    """Gradients of the pre-activation and of the bias from the output: selu'(x) is scale for
    x > 0 and scale * alpha * exp(x) = out + scale * alpha otherwise."""
    d_pre = grad * torch.where(out > 0, SELU_SCALE, out + SELU_SCALE * SELU_ALPHA)
    return d_pre, d_pre.sum(1)


@kernel
def bias_relu_backward(grad: Tensor, out: Tensor) -> tuple[Tensor, Tensor]:
    """relu'(x) = 1[out > 0]."""
    d_pre = grad * (out > 0).to(grad.dtype)
    return d_pre, d_pre.sum(1)


# activation -> (forward kernel, backward kernel)
BIAS_ACTIVATION: dict[str, tuple[Kernel, Kernel]] = {
    "selu": (bias_selu, bias_selu_backward),
    "relu": (bias_relu, bias_relu_backward),
}


class _DenseLayer(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, activation: str, mode: Mode):  # type: ignore[override]
        forward_kernel, ctx.backward_kernel = BIAS_ACTIVATION[activation]
        out = forward_kernel(mode.compiled, mode.bmm(x, weight.transpose(1, 2)), bias)
        ctx.save_for_backward(x, weight, out)
        ctx.mode = mode
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        x, weight, out = ctx.saved_tensors
        mode: Mode = ctx.mode
        d_pre, d_bias = ctx.backward_kernel(mode.compiled, grad, out)
        # a bf16 product's result back in the parameters' precision
        d_x = mode.bmm(d_pre, weight).to(x.dtype) if ctx.needs_input_grad[0] else None
        d_weight = mode.bmm(d_pre.transpose(1, 2), x).to(weight.dtype) if ctx.needs_input_grad[1] else None
        return d_x, d_weight, d_bias if ctx.needs_input_grad[2] else None, None, None


def dense_layer(x: Tensor, weight: Tensor, bias: Tensor, activation: str, mode: Mode = EAGER) -> Tensor:
    """act(x W^T + b): x [members, M, in], weight [members, out, in], bias [members, out]."""
    if activation not in BIAS_ACTIVATION:
        raise ValueError(f"unknown activation {activation!r} ({' or '.join(BIAS_ACTIVATION)})")
    if torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad or bias.requires_grad):
        return _DenseLayer.apply(x, weight, bias, activation, mode)
    return BIAS_ACTIVATION[activation][0](mode.compiled, mode.bmm(x, weight.transpose(1, 2)), bias)
