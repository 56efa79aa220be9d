"""qcsane: QC_SANE, robust continuous control with spiking actor ensembles and quantile critics.

The public names load on first use (PEP 562), so ``qcsane --version`` and ``--help`` answer
without importing torch. Importing qcsane changes nothing of the process: no environment variable,
no random seed, no torch setting (torch.compile's cache folder is set when qcsane first compiles).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from qcsane.version import __version__

if TYPE_CHECKING:
    from qcsane.algorithm import QCSANE
    from qcsane.config import Config, ConfigError
    from qcsane.model import Model, ModelError
    from qcsane.runtime import Runtime

_PUBLIC = {
    "QCSANE": "qcsane.algorithm",
    "Config": "qcsane.config",
    "ConfigError": "qcsane.config",
    "Model": "qcsane.model",
    "ModelError": "qcsane.model",
    "Runtime": "qcsane.runtime",
}
__all__ = ["QCSANE", "Config", "ConfigError", "Model", "ModelError", "Runtime", "__version__"]


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        value = getattr(importlib.import_module(_PUBLIC[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'qcsane' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_PUBLIC})
