"""How the math is executed: device, backend and threads. Not hyper-parameters.

A model's identity is its :class:`~qcsane.config.Config`; the same model runs on any
device and backend with the same function. ``config.json`` records the runtime of a run
for provenance, but loading a model never requires the runtime it was trained with.

Backends (all compute the function that :mod:`qcsane.reference` defines; tests hold them
equal to it):

* ``stacked``: every ensemble (the n agents, the m critics) is one set of stacked
  weights, one batched product per layer; the spiking network is evaluated layer by
  layer with a hand-written backward; elementwise kernels run eagerly.
* ``compiled`` (default): ``stacked`` with the elementwise kernels fused by
  ``torch.compile`` (a one-off compile of 5-15 s; eager, with one warning, where no
  compiler works).

The published structure itself (one module per agent, time step by time step) is
:mod:`qcsane.reference`: the specification and the benchmark baseline, not a training
backend.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from qcsane.errors import ConfigError

DEVICES = ("auto", "cpu", "cuda")
BACKENDS = ("stacked", "compiled")


@dataclass(frozen=True)
class Runtime:
    """Where and how a model runs."""

    device: str = "auto"
    """'auto' (CUDA when available), 'cpu', 'cuda' or 'cuda:N'."""
    backend: str = "compiled"
    """'stacked' (eager kernels) or 'compiled' (torch.compile'd kernels); the same function."""
    threads: int | None = None
    """torch CPU threads (None: torch's default)."""

    def __post_init__(self) -> None:
        if self.device.split(":")[0] not in DEVICES:
            raise ConfigError(f"device must be one of {', '.join(DEVICES)} (or cuda:N); got {self.device!r}")
        if self.backend not in BACKENDS:
            raise ConfigError(f"backend must be one of {', '.join(BACKENDS)}; got {self.backend!r}")
        if self.threads is not None and (isinstance(self.threads, bool) or self.threads < 1):
            raise ConfigError(f"threads must be a positive integer, got {self.threads!r}")

    @property
    def compiled(self) -> bool:
        """Whether the networks call the torch.compile'd kernels."""
        return self.backend == "compiled"

    def torch_device(self) -> torch.device:
        """'auto' -> CUDA when available, else CPU; 'cuda' without a GPU is an error."""
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"device {self.device!r} requested but torch.cuda.is_available() is False")
        return torch.device(self.device)

    def apply_threads(self) -> None:
        """Set torch's CPU thread count if one was chosen."""
        if self.threads is not None:
            torch.set_num_threads(self.threads)

    def replace(self, **overrides: Any) -> Runtime:
        """A copy with the given fields changed; None leaves a field as it is."""
        return dataclasses.replace(self, **{k: v for k, v in overrides.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_legacy(cls, values: dict[str, Any]) -> Runtime:
        """The runtime a mapping of Config fields asked for in older versions (device, fast, compile)."""
        device = values.get("device", "auto")
        compiled = bool(values.get("fast", True)) and bool(values.get("compile", True))
        return cls(device=str(device), backend="compiled" if compiled else "stacked")
