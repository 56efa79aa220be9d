"""How the fast path executes: its elementwise kernels eager or compiled, its matrix products in fp32 or bf16.

bf16 is mixed precision: parameters, optimiser state, neuron state (currents, voltages),
log-probabilities, targets, losses and Polyak averaging stay float32; only the operands
of the matrix products are rounded to bfloat16 (spikes, 0 or 1, lose nothing), the
products accumulate in float32 on the matrix units (AMX on Intel CPUs, tensor cores on
GPUs), and their results come back as float32.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class Mode:
    """Execution of the fast path; the function computed is the same in every mode (up to rounding in bf16)."""

    compiled: bool = False
    """Call the torch.compile'd kernels."""
    bf16: bool = False
    """Matrix products with bfloat16 operands and float32 results."""

    @property
    def operand_dtype(self) -> torch.dtype | None:
        """The dtype kernels may emit products' operands in (spikes, gradients), or None: as computed."""
        return torch.bfloat16 if self.bf16 else None

    def bmm(self, a: Tensor, b: Tensor) -> Tensor:
        """a @ b per member, [n, M, K] x [n, K, N] -> [n, M, N].

        In bf16 the result is bf16 too (torch has no float32-output bf16 product on a CPU);
        its consumers upcast it: the fused kernels on the fly, gradients to their parameter's dtype.
        """
        if not self.bf16:
            return torch.bmm(a, b)
        return torch.bmm(a.to(torch.bfloat16), b.to(torch.bfloat16))

    def affine(self, x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
        """x W^T + b per member: x [n, M, in], weight [n, out, in], bias [n, out]."""
        if not self.bf16:
            return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))
        return self.bmm(x, weight.transpose(1, 2)) + bias.unsqueeze(1)  # bf16 + float32 bias: float32

    def eager(self) -> Mode:
        """The same products with eager kernels."""
        return dataclasses.replace(self, compiled=False)


EAGER = Mode()
"""Eager kernels, float32 products."""
