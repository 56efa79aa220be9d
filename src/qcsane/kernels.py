"""Elementwise kernels run as written (eager) or fused by torch.compile: the same math either way.

A kernel is a plain function of tensors registered here by name. ``run_kernel(name,
compiled, ...)`` calls it eagerly, or through ``torch.compile`` so that its chain of
elementwise operations becomes one pass over memory. Where compilation is unavailable
(no C++ compiler on a CPU, no Triton for a GPU) the first failure is reported once as a
warning and that kernel runs eagerly from then on.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, TypeVar

import torch

KernelFn = TypeVar("KernelFn", bound=Callable[..., Any])

KERNELS: dict[str, Callable[..., Any]] = {}
_COMPILED: dict[str, Any] = {}
_COMPILE_FAILED: set[str] = set()  # kernels that failed to compile here: eager from then on


def kernel(fn: KernelFn) -> KernelFn:
    """Register ``fn`` as a kernel under its own name."""
    KERNELS[fn.__name__] = fn
    return fn


def compile_failed() -> bool:
    """Whether torch.compile has failed for any kernel in this process (those run eagerly)."""
    return bool(_COMPILE_FAILED)


def run_kernel(name: str, compiled: bool, *args: Any) -> Any:
    """Call kernel ``name``, eagerly or compiled.

    Kernels run inside custom autograd functions (or without gradient), so their inputs are
    taken detached: to the compiler a parameter is then a plain tensor, whose sizes may vary
    between calls without a recompilation each.
    """
    fn = KERNELS[name]
    args = tuple(a.detach() if isinstance(a, torch.Tensor) else a for a in args)
    if not compiled or name in _COMPILE_FAILED:
        return fn(*args)
    if name not in _COMPILED:
        # dynamic: one graph serves every ensemble, batch and layer size (sizes 0 and 1 aside);
        # specialising on sizes would recompile per shape and, past torch's limit of 8 graphs
        # per function, fail.
        _COMPILED[name] = torch.compile(fn, fullgraph=True, dynamic=True)
    try:
        return _COMPILED[name](*args)
    except Exception as exc:  # noqa: BLE001 - any compiler failure; a real bug re-raises eagerly below
        if not _COMPILE_FAILED:
            warnings.warn(f"torch.compile of a fused kernel failed, using eager kernels: {exc!r:.300}", stacklevel=2)
        _COMPILE_FAILED.add(name)
        return fn(*args)
