"""Where qcsane keeps what it can reuse between processes (no torch import: set before torch reads it)."""

from __future__ import annotations

import os
from pathlib import Path


def compile_cache_dir() -> Path:
    """Where torch.compile keeps its artifacts for qcsane: ``$TORCHINDUCTOR_CACHE_DIR`` when set, else
    ``$XDG_CACHE_HOME/qcsane/torch-compile`` (``~/.cache`` without XDG_CACHE_HOME)."""
    if os.environ.get("TORCHINDUCTOR_CACHE_DIR"):
        return Path(os.environ["TORCHINDUCTOR_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "qcsane" / "torch-compile"


def use_compile_cache() -> None:
    """Point Inductor at :func:`compile_cache_dir` unless a folder is set already. Inductor fixes its folder
    the first time any compile asks for it (and writes it, the system temp folder by default, into the
    environment), so qcsane's compile paths call this right before they compile; importing qcsane does not:
    a program's own compiles keep torch's default until qcsane compiles."""
    os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", str(compile_cache_dir()))
