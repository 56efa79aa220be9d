"""What decides float rounding on this machine: the CPU, the instruction sets the kernels use, the threads and
the libraries. Every run records it (``config.json``'s ``hardware``), and ``qcsane reproduce`` compares it
with the reproducing machine's, so "the hardware differs" is told apart from "the code changed".

Four kernel families pick their instruction set at run time, each on its own:

* ATen's vectorised CPU kernels (``torch.backends.cpu.get_cpu_capability()``; ``ATEN_CPU_CAPABILITY`` pins it);
* oneDNN, behind linear layers and convolutions (the CPU's best, unless ``ONEDNN_MAX_CPU_ISA`` caps it);
* MKL's BLAS (its code path: ``MKL_CBWR`` fixes one, ``MKL_ENABLE_INSTRUCTIONS`` caps it);
* Inductor's generated C++ for compiled updates (its vector ISA; only asked where a run compiles).
"""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path
from typing import Any

PINS = ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS", "QCSANE_PORTABLE")
"""The environment variables that pin an instruction set (recorded when set)."""
FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_bf16")
"""The CPU flags that tell this project's machine kinds apart (Xeon with AMX, EPYC with AVX-512 BF16, AVX2 only)."""


@functools.cache
def cpu() -> tuple[str, frozenset[str]]:
    """The CPU's model name and every flag it has (Linux's /proc/cpuinfo; elsewhere the platform's name, no flags)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine(), frozenset()
    model = next((line.split(":", 1)[1].strip() for line in text.splitlines() if line.startswith("model name")), "")
    flags = next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), [])
    return model or platform.machine(), frozenset(flags)


def _onednn_isa(flags: frozenset[str]) -> str:
    """oneDNN's choice: ONEDNN_MAX_CPU_ISA where set, else the best the CPU has (oneDNN's own order)."""
    pinned = os.environ.get("ONEDNN_MAX_CPU_ISA")
    if pinned:
        return pinned.lower()
    for isa, need in (
        ("avx512_core_amx", "amx_tile"),
        ("avx512_core_bf16", "avx512_bf16"),
        ("avx512_core_vnni", "avx512_vnni"),
        ("avx512_core", "avx512f"),
        ("avx2", "avx2"),
    ):
        if need in flags:
            return isa
    return "sse41"


def identity(compiled: bool = False) -> dict[str, Any]:
    """This process's hardware identity; ``compiled``: also Inductor's vector ISA (importing Inductor costs seconds)."""
    import torch

    model, flags = cpu()
    isa: dict[str, Any] = {
        "aten": torch.backends.cpu.get_cpu_capability(),
        "onednn": _onednn_isa(flags),
        "mkl": os.environ.get("MKL_CBWR")
        or ("auto, up to " + os.environ.get("MKL_ENABLE_INSTRUCTIONS", "the CPU's best")),
        "inductor": None,
    }
    if compiled:
        from torch._inductor import cpu_vec_isa

        isa["inductor"] = str(cpu_vec_isa.pick_vec_isa()) or "none"
    config = torch.__config__.show()
    libraries: dict[str, str] = {"torch": str(torch.__version__)}
    for name, marker in (("mkl", "Math Kernel Library Version "), ("onednn", "MKL-DNN v")):
        if marker in config:
            libraries[name] = config.split(marker, 1)[1].split()[0].rstrip("-")
    return {
        "cpu": model,
        "machine": platform.machine(),
        "flags": [f for f in FLAGS if f in flags],
        "isa": isa,
        "threads": torch.get_num_threads(),
        "libraries": libraries,
        "pins": {k: os.environ[k] for k in PINS if k in os.environ},
    }


def kernel_differences(recorded: dict[str, Any] | None, current: dict[str, Any]) -> list[str]:
    """What differs between two identities in what decides rounding ('isa.aten: AVX2 -> AVX512', ...); a record
    from before runs recorded their hardware gives ``['hardware unrecorded']``."""
    if not recorded:
        return ["hardware unrecorded"]
    out = []
    for key in ("aten", "onednn", "mkl", "inductor"):
        a, b = recorded.get("isa", {}).get(key), current.get("isa", {}).get(key)
        if a is not None and b is not None and a != b:
            out.append(f"isa.{key}: {a} -> {b}")
    for key in ("threads", "machine"):
        if recorded.get(key) != current.get(key):
            out.append(f"{key}: {recorded.get(key)} -> {current.get(key)}")
    for key, version in recorded.get("libraries", {}).items():
        if current.get("libraries", {}).get(key) != version:
            out.append(f"{key}: {version} -> {current.get('libraries', {}).get(key)}")
    return out


def describe(identity: dict[str, Any]) -> str:
    """One line: 'AMD EPYC (avx2, avx512f, ...): ATen AVX512, oneDNN avx512_core_bf16, MKL auto, 1 thread'."""
    isa = identity.get("isa", {})
    inductor = f", Inductor {isa['inductor']}" if isa.get("inductor") else ""
    return (
        f"{identity.get('cpu')} ({', '.join(identity.get('flags', []))}): ATen {isa.get('aten')}, oneDNN "
        f"{isa.get('onednn')}, MKL {isa.get('mkl')}{inductor}, {identity.get('threads')} thread(s)"
    )
