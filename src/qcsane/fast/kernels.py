"""Elementwise kernels run as written (eager) or fused by torch.compile: the same math either way.

A kernel is a plain function of tensors wrapped by :func:`kernel` into a :class:`Kernel`
object that callers hold by reference: ``lif_forward(compiled, syn, bias, c)`` calls it
eagerly, or through ``torch.compile`` so that its chain of elementwise operations becomes
one pass over memory. Where compilation is unavailable (no C++ compiler on a CPU, no
Triton for a GPU) the first failure is reported once per process as a warning and that
kernel runs eagerly from then on.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch

from qcsane.caches import use_compile_cache

KERNELS: list[Kernel] = []
"""Every kernel defined, for tests and diagnostics."""
_warned = False


class Kernel:
    """One elementwise kernel: ``kernel(compiled, *args)``; ``kernel.fn`` is the plain function."""

    def __init__(self, fn: Callable[..., Any]) -> None:
        self.fn = fn
        self.__name__ = fn.__name__
        self.__doc__ = fn.__doc__
        self.compiled_fn: Callable[..., Any] | None = None
        self.failed = False  # torch.compile failed for it here: eager from then on

    def __repr__(self) -> str:
        return f"Kernel({self.__name__})"

    def __call__(self, compiled: bool, *args: Any) -> Any:
        """Call the kernel, eagerly or compiled.

        Kernels run inside custom autograd functions (or without gradient), so their inputs
        are taken detached: to the compiler a parameter is then a plain tensor, whose sizes
        may vary between calls without a recompilation each.
        """
        args = tuple(a.detach() if isinstance(a, torch.Tensor) else a for a in args)
        if not compiled or self.failed:
            return self.fn(*args)
        if self.compiled_fn is None:
            # dynamic: one graph serves every ensemble, batch and layer size (sizes 0 and 1 aside);
            # specialising on sizes would recompile per shape and, past torch's limit of 8 graphs
            # per function, fail.
            use_compile_cache()  # qcsane's cache, unless Inductor already has a folder (the user's, or its own)
            self.compiled_fn = torch.compile(self.fn, fullgraph=True, dynamic=True)
        try:
            return self.compiled_fn(*args)
        except Exception as exc:  # noqa: BLE001 - any compiler failure; a real bug re-raises eagerly below
            global _warned
            if not _warned:
                warnings.warn(
                    f"torch.compile of a fused kernel failed, using eager kernels: {exc!r:.300}", stacklevel=2
                )
                _warned = True
            self.failed = True
            return self.fn(*args)


def kernel(fn: Callable[..., Any]) -> Kernel:
    """Decorator: make ``fn`` a :class:`Kernel`."""
    k = Kernel(fn)
    KERNELS.append(k)
    return k
