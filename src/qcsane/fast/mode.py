"""How the fast path executes: its elementwise kernels eager or compiled, its matrix products in fp32 or bf16.

bf16 is mixed precision: parameters, optimiser state, neuron state (currents, voltages),
log-probabilities, targets, losses and Polyak averaging stay float32; only the operands
of the matrix products are rounded to bfloat16 (spikes, 0 or 1, lose nothing), the
products accumulate in float32 on the matrix units (AMX on Intel CPUs, tensor cores on
GPUs), and their results come back as float32.

Compiled kernels serve the passes whose shapes are fixed: those with gradient (only the
update has them) and every pass inside :func:`update_scope` (the update's target pass).
Other passes (acting, test episodes) come in many batch shapes, each of which would cost
another compilation, and run eagerly. The networks hold a :class:`Mode` (``stacked`` and
fp32 until :func:`qcsane.accelerate.execution` sets another) and ask it for each pass.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor

_IN_UPDATE = contextvars.ContextVar("qcsane_in_update", default=False)
_PLAIN = contextvars.ContextVar("qcsane_plain", default=False)


@contextlib.contextmanager
def update_scope() -> Iterator[None]:
    """Inside, every pass has the update's fixed shapes: compiled kernels serve passes without gradient too."""
    token = _IN_UPDATE.set(True)
    try:
        yield
    finally:
        _IN_UPDATE.reset(token)


@contextlib.contextmanager
def plain_scope() -> Iterator[None]:
    """Inside, every pass runs eagerly with float32 products, whatever mode a network holds.

    For passes of arbitrary shapes that need gradients but are not the update (an attack's
    gradient with respect to the observation): compiled kernels would compile again for each
    shape, and bf16 would round the gradient the attack follows.
    """
    token = _PLAIN.set(True)
    try:
        yield
    finally:
        _PLAIN.reset(token)


@dataclass(frozen=True)
class Mode:
    """Execution of the fast path; the function computed is the same in every mode (up to rounding in bf16)."""

    compiled: bool = False
    """Call the torch.compile'd kernels (where shapes are fixed: :meth:`active`)."""
    bf16: bool = False
    """Matrix products with bfloat16 operands and float32 results."""

    @property
    def operand_dtype(self) -> torch.dtype | None:
        """The dtype kernels may emit products' operands in (spikes, gradients), or None: as computed."""
        return torch.bfloat16 if self.bf16 else None

    def active(self) -> Mode:
        """This pass's mode: compiled kernels only with gradient or inside :func:`update_scope`."""
        # torch.compile cannot trace a ContextVar read: each one would break a compiled update into pieces that
        # run and round otherwise (20 breaks per update, measured). A plain scope is never inside a compiled
        # program (the attacks run eagerly), so while compiling it is not asked.
        if not torch.compiler.is_compiling() and _PLAIN.get():
            return EAGER
        if self.compiled and not (torch.is_grad_enabled() or _IN_UPDATE.get()):
            return dataclasses.replace(self, compiled=False)
        return self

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


EAGER = Mode()
"""Eager kernels, float32 products."""


class Executes:
    """A network part that runs in a :class:`Mode`, set from above (:func:`qcsane.accelerate.set_mode`).

    Every module that holds parameters is one (set_mode refuses a network with another), so no
    layer can silently stay in another mode.
    """

    mode: Mode = EAGER
