"""Portable mode: every kernel family pinned to AVX2, an instruction set every x86-64 machine of this project
has, so machines of different kinds (Xeon with AMX, EPYC with AVX-512 BF16, EPYC with AVX2 only) round
alike and train bit for bit alike. Off by default: it is slower where the CPU has more (docs/speed.md).

The pins are environment variables the libraries read once, when they first run a kernel, so they must be
in place before torch loads: ``qcsane ... --portable`` sets them before its first import of torch
(:func:`enter`); a Python program sets ``QCSANE_PORTABLE=1`` and :data:`PINS` in its environment before it
starts, and ``Runtime(portable=True)`` refuses to run where they are not in effect. Inductor's C++ for a compiled
update is pinned in-process (:func:`apply`: its vector width), since it decides when it compiles.
"""

from __future__ import annotations

import os
import sys

from qcsane.errors import ConfigError

FLAG = "QCSANE_PORTABLE"
PINS = {
    "ATEN_CPU_CAPABILITY": "avx2",  # ATen's vectorised kernels
    "ONEDNN_MAX_CPU_ISA": "AVX2",  # oneDNN (linear layers)
    "MKL_CBWR": "AVX2",  # MKL's conditional numerical reproducibility: one code path on every CPU with AVX2
    "MKL_ENABLE_INSTRUCTIONS": "AVX2",
}
"""The environment a portable process runs in (besides ``QCSANE_PORTABLE=1``)."""
INDUCTOR_SIMDLEN = 256
"""Inductor's vector width in bits in portable mode: AVX2's."""


def environment(base: dict[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) with the pins and ``QCSANE_PORTABLE=1``."""
    return {**(dict(os.environ) if base is None else base), **PINS, FLAG: "1"}


def requested() -> bool:
    return os.environ.get(FLAG) == "1"


def missing() -> list[str]:
    """The pins not in effect in this process (empty: it is portable)."""
    wrong = [f"{k}={v}" for k, v in PINS.items() if os.environ.get(k) != v]
    import torch

    if torch.backends.cpu.get_cpu_capability() not in ("AVX2", "DEFAULT"):
        wrong.append(f"ATen kernels at {torch.backends.cpu.get_cpu_capability()} (torch loaded before the pin)")
    return wrong


def apply() -> None:
    """Pin what can be pinned in-process (Inductor's vector width); refuse where the environment pins are missing."""
    gaps = missing()
    if gaps:
        raise ConfigError(
            "portable mode needs its pins in the environment before torch loads, and these are not: "
            f"{', '.join(gaps)}; run the qcsane command with --portable (it restarts itself pinned), or start Python "
            f"with {FLAG}=1 and {' '.join(f'{k}={v}' for k, v in PINS.items())}"
        )
    from torch._inductor import config

    config.cpp.simdlen = INDUCTOR_SIMDLEN


def enter() -> None:
    """Pin this process, which has not loaded torch yet (the command line's --portable, or a portable run's
    reproduction); where torch is loaded already the pins would not take: refused, saying how."""
    if requested() and not [k for k, v in PINS.items() if os.environ.get(k) != v]:
        return
    if "torch" in sys.modules:
        raise ConfigError(
            f"portable mode must be chosen before torch loads: start Python with {FLAG}=1 and "
            f"{' '.join(f'{k}={v}' for k, v in PINS.items())} (the qcsane command's --portable does this itself)"
        )
    os.environ.update(environment())
