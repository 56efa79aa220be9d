"""How the math is executed: device, backend, precision and threads. Not hyper-parameters.

A model's identity is its :class:`~qcsane.config.Config`; the same model runs on any
device and backend with the same function. ``config.json`` records the runtime of a run
for provenance, but loading a model never requires the runtime it was trained with.

Backends (all compute the function that :mod:`qcsane.reference` defines; tests hold them
equal to it):

* ``stacked``: every ensemble (the n agents, the m critics) is one set of stacked
  weights, one batched product per layer; the spiking network is evaluated layer by
  layer with a hand-written backward; elementwise kernels run eagerly.
* ``compiled``: ``stacked`` with the elementwise kernels fused by
  ``torch.compile`` (a one-off compile of 5-15 s; eager, with one warning, where no
  compiler works).
* ``compiled-update`` (default, the fastest: docs/speed.md): the whole update (critics,
  agents, optimiser steps, Polyak) handed to ``torch.compile`` as one program, LeanRL-style,
  over the ``stacked`` code (a one-off compile of 10-60 s, and again for each agent that
  becomes the selected one; on CUDA replayed as CUDA graphs).

Precisions: ``fp32`` (default, the paper's); ``bf16``, mixed precision on the matrix
units (float32 master weights, optimiser state, neuron state, losses and targets; bfloat16
operands of the matrix products, see :mod:`qcsane.fast.mode`); ``tf32`` (CUDA only:
float32 products on the tensor cores with TF32 rounding of the operands).

The published structure itself (one module per agent, time step by time step) is
:mod:`qcsane.reference`: the specification and the benchmark baseline, not a training
backend.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from qcsane.errors import ConfigError
from qcsane.hardware import cpu

if TYPE_CHECKING:
    import torch

DEVICES = ("auto", "cpu", "cuda")
BACKENDS = ("stacked", "compiled", "compiled-update")
PRECISIONS = ("fp32", "bf16", "tf32")
ACTING = ("numpy", "torch")


@dataclass(frozen=True)
class Runtime:
    """Where and how a model runs."""

    device: str = "auto"
    """'auto' (CUDA when available), 'cpu', 'cuda' or 'cuda:N'."""
    backend: str = "compiled-update"
    """'stacked' (eager kernels), 'compiled' (compiled kernels) or 'compiled-update' (the update compiled whole)."""
    precision: str = "fp32"
    """'fp32', 'bf16' (mixed precision: bfloat16 operands of the matrix products) or 'tf32' (CUDA)."""
    threads: int | None = None
    """torch CPU threads (None: torch's default)."""
    acting: str = "numpy"
    """One action at a time (training, predict): 'numpy' (on a CPU copy of the weights) or 'torch' (on the device)."""
    portable: bool = False
    """Every kernel family pinned to AVX2 (:mod:`qcsane.portable`): bit for bit across CPU kinds, slower."""

    def __post_init__(self) -> None:
        if self.device.split(":")[0] not in DEVICES:
            raise ConfigError(f"device must be one of {', '.join(DEVICES)} (or cuda:N); got {self.device!r}")
        if self.backend not in BACKENDS:
            raise ConfigError(f"backend must be one of {', '.join(BACKENDS)}; got {self.backend!r}")
        if self.precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {', '.join(PRECISIONS)}; got {self.precision!r}")
        if self.acting not in ACTING:
            raise ConfigError(f"acting must be one of {', '.join(ACTING)}; got {self.acting!r}")
        if not isinstance(self.portable, bool):
            raise ConfigError(f"portable must be true or false, got {self.portable!r}")
        if self.threads is not None and (isinstance(self.threads, bool) or self.threads < 1):
            raise ConfigError(f"threads must be a positive integer, got {self.threads!r}")

    def torch_device(self) -> torch.device:
        """'auto' -> CUDA when available, else CPU; 'cuda' without a GPU is an error; tf32 needs CUDA."""
        import torch  # here, not at the top: `qcsane --version` and `--help` never load torch

        if self.device == "auto":
            device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        elif self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"device {self.device!r} requested but torch.cuda.is_available() is False")
        else:
            device = torch.device(self.device)
        if self.precision == "tf32" and device.type != "cuda":
            raise ConfigError("precision tf32 needs a CUDA device (on a CPU use fp32 or bf16)")
        return device

    def apply_precision(self) -> None:
        """Switch what precision needs process-wide (tf32: torch's CUDA float32 products), as a model is built."""
        if self.precision == "tf32":
            import torch

            torch.backends.cuda.matmul.allow_tf32 = True
            torch.backends.cudnn.allow_tf32 = True

    def apply_threads(self) -> None:
        """Set torch's CPU thread count if one was chosen."""
        if self.threads is not None:
            import torch

            torch.set_num_threads(self.threads)

    def replace(self, **overrides: Any) -> Runtime:
        """A copy with the given fields changed; None leaves a field as it is."""
        return dataclasses.replace(self, **{k: v for k, v in overrides.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")
"""The CPU features that decide which backend and precision are fast here."""


def cpu_flags() -> list[str]:
    """Which of :data:`CPU_FLAGS` this CPU has (:func:`qcsane.hardware.cpu`; none where it reads no flags)."""
    flags = cpu()[1]
    return [f for f in CPU_FLAGS if f in flags]


def has_bf16_units() -> bool:
    return any(f in cpu_flags() for f in ("avx512_bf16", "amx_bf16"))


def oversubscription(threads: int) -> str | None:
    """A warning when ``threads`` torch threads would compete with other work for the cores (load average),
    else None. Oversubscribed, an update can be several times slower (measured 2,525 ms against 217 ms with
    one thread on a loaded 2-core machine); the thread count is not changed silently (results may depend on it)."""
    import os

    cores = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except OSError:
        return None
    if threads <= 1 or load + threads <= cores + 0.5:
        return None
    return (
        f"other processes keep {load:.1f} of this machine's {cores} cores busy and torch uses {threads} threads: "
        "updates may be several times slower than with fewer threads; consider --threads 1 (Runtime(threads=1))"
    )
