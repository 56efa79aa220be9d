"""Speed by composition: how a :class:`~qcsane.model.Model` runs as its :class:`~qcsane.runtime.Runtime` says.

The model computes one function; this module says how it runs, LeanRL's way, and the model
composes it when it is built (:func:`execution`): the networks get a
:class:`~qcsane.fast.mode.Mode` (compiled elementwise kernels, bf16 products), the model's plain
:meth:`~qcsane.model.Model.update_step` is wrapped (``torch.compile`` as a whole, CUDA graphs on a
GPU), and one action at a time runs in NumPy (:mod:`qcsane.acting`, the runtime's acting). The
tests hold every runtime equal to the plain model and the plain model to the reference.

Compiled artifacts persist between processes in torch's caches under
:func:`qcsane.caches.compile_cache_dir` (``$TORCHINDUCTOR_CACHE_DIR`` when set, else
``~/.cache/qcsane/torch-compile``), so a second run with the same shapes compiles in a
fraction of the time; delete the folder to clear them.
"""

from __future__ import annotations

import copy
import logging
import warnings
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from qcsane.caches import use_compile_cache
from qcsane.errors import TrainingError
from qcsane.fast.mode import Executes, Mode, update_scope
from qcsane.runtime import Runtime, has_bf16_units

Step = Callable[[dict[str, Tensor], dict[str, Tensor]], dict[str, Tensor]]


def compile_update(
    step: Step, cuda_graphs: bool = False, snapshot: Callable[[], Callable[[], None]] | None = None
) -> Step:
    """``step`` under torch.compile as a whole (critics, agents, optimisers, Polyak: one program).

    Compiled on the first call (30-120 s on a CPU, a fraction with warm caches); the selected
    agent is data, so selecting another does not recompile. Where the first call fails, the failure
    is reported once as a warning and ``step`` runs eagerly from then on, on the state from before
    that call: ``snapshot()`` (taken before the first call only) returns what restores it, since a
    compiled program can fail after it changed parameters or optimiser state in place. A later
    failure (a generated kernel that fails at run time) stops the run with one line instead: its
    state may be partly updated, and a checkpoint is the exact way back.
    ``cuda_graphs``: torch.compile's mode "reduce-overhead", which replays the update as CUDA graphs.
    """
    use_compile_cache()  # before Inductor first asks for its folder: it keeps the one it gets
    # Adam's step carries profiler annotations that dynamo ignores (harmlessly) and says so once per run
    logging.getLogger("torch._dynamo.variables.ctx_manager").setLevel(logging.ERROR)
    compiled = torch.compile(step, mode="reduce-overhead" if cuda_graphs else None)
    failed, calls = False, 0

    def run(b: dict[str, Tensor], noise: dict[str, Tensor]) -> dict[str, Tensor]:
        nonlocal failed, calls
        if failed:
            return step(b, noise)
        restore = snapshot() if snapshot is not None and calls == 0 else None
        try:
            out = compiled(b, noise)
        except Exception as exc:  # noqa: BLE001 - any compiler failure; a real bug re-raises eagerly below
            if calls:
                raise TrainingError(
                    f"the compiled update failed at run time in update {calls + 1} ({exc!r:.200}); the model may be "
                    "partly updated, so it is not retried: resume from the last checkpoint, with --backend stacked "
                    "if it fails again"
                ) from exc
            if restore is not None:
                restore()
            warnings.warn(f"torch.compile of the whole update failed, running it eagerly: {exc!r:.300}", stacklevel=2)
            failed = True
            return step(b, noise)
        calls += 1
        return out

    return run


def _snapshot(model: Any) -> Callable[[], None]:
    """What puts ``model``'s trainable state (networks, optimisers, alpha) back as it is now."""
    saved = copy.deepcopy(model.model_state())
    return lambda: model.load_model_state(saved)


_WARNED: list[bool] = []


def execution(model: Any, runtime: Runtime) -> tuple[Step, Runtime]:
    """How ``model`` (a :class:`~qcsane.model.Model` being built) runs as ``runtime`` says: its networks' mode
    (backend, precision), and the update step to call with the runtime it records, on the model's device.

    The model composes this when it is built (``Model(..., runtime=...)``); nothing here assigns over a model.
    The function is unchanged (bf16: up to the rounding of its products). Threads and seeds are not set
    here: they belong to the process (the trainer, the CLI).
    """
    device = runtime.torch_device()
    if runtime.device != "auto" and device != model.device:
        raise ValueError(f"the model lives on {model.device}, the runtime asks for {device}")
    if runtime.precision == "bf16" and device.type == "cpu" and not has_bf16_units() and not _WARNED:
        _WARNED.append(True)  # once per process
        warnings.warn(
            "precision bf16 on a CPU without bf16 units (AVX-512 BF16 or AMX): its products are emulated and the "
            "update is slower than fp32 (0.24x measured, docs/speed.md); use fp32 here",
            stacklevel=3,
        )
    runtime.apply_precision()
    if runtime.portable and device.type == "cpu":
        from qcsane import portable

        portable.apply()  # refuses where the process was not started pinned
    # compiled-update traces the eager kernels whole; compiled calls the per-kernel compiled ones
    mode = Mode(compiled=runtime.backend == "compiled", bf16=runtime.precision == "bf16")
    for net in (model.actor, model.critic, model.critic_target):
        set_mode(net, mode)
    step: Step = model.update_step
    if runtime.backend == "compiled":
        step = _in_update_scope(step)
    elif runtime.backend == "compiled-update":
        step = compile_update(step, cuda_graphs=model.device.type == "cuda", snapshot=lambda: _snapshot(model))
    if runtime.acting == "numpy":
        step = _then(step, model.policy.updated)  # the NumPy path's CPU copy is stale after each round
    return step, runtime.replace(device=str(model.device))


def set_mode(net: torch.nn.Module, mode: Mode) -> torch.nn.Module:
    """How every layer of ``net`` executes (its kernels eager or compiled, its products fp32 or bf16).

    A module that holds parameters but runs in no mode (not an :class:`~qcsane.fast.mode.Executes`)
    is refused: it would silently keep computing in another precision.
    """
    for module in net.modules():
        if isinstance(module, Executes):
            module.mode = mode
        elif any(True for _ in module.parameters(recurse=False)):
            raise TypeError(
                f"{type(module).__name__} holds parameters but is not a qcsane.fast.mode.Executes: "
                "it cannot follow the runtime's backend and precision"
            )
    return net


def _in_update_scope(step: Step) -> Step:
    """The update with compiled kernels for its passes without gradient too (its shapes are fixed)."""

    def run(b: dict[str, Tensor], noise: dict[str, Tensor]) -> dict[str, Tensor]:
        with update_scope():
            return step(b, noise)

    return run


def _then(step: Step, after: Callable[[], None]) -> Step:
    def run(b: dict[str, Tensor], noise: dict[str, Tensor]) -> dict[str, Tensor]:
        out = step(b, noise)
        after()
        return out

    return run
