"""Taking a trained actor off the training machine: spike statistics and energy, NIR and ONNX export.

The consumers (onnx, onnxruntime, nir, nirtorch, snntorch) are the optional extra ``qcsane[deploy]``.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from qcsane.errors import QcsaneError


def require(module: str, package: str | None = None) -> ModuleType:
    """Import ``module`` or say which package is missing and how to install it."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise QcsaneError(
            f"this command needs the package {package or module} ({exc}); install it with: pip install 'qcsane[deploy]'"
        ) from exc
