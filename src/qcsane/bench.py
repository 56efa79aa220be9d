"""Update speed of every backend against the reference (published structure), FLOPs, peak, acting latency.

Everything is measured in one process with one thread count: medians over repeats after
warm-up, the update variants timed in alternating blocks. The baseline is
:class:`qcsane.reference.ReferenceQCSANE`.
"""

from __future__ import annotations

import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from qcsane.config import Config
from qcsane.envs import SpaceSpec
from qcsane.hardware import cpu
from qcsane.model import Model
from qcsane.parity import to_reference
from qcsane.runtime import BACKENDS, CPU_FLAGS, Runtime, cpu_flags


def update_flops(config: Config, obs_dim: int, act_dim: int, batch: int) -> dict[str, float]:
    """Matrix-product FLOPs of one update (2 per multiply-add; elementwise work not counted).

    forward = 1x, a backward with weight and input gradients = 2x, input gradients only = 1x.
    """
    h = list(config.hidden_sizes)
    snn = [obs_dim * config.encoder_pop_dim, *h, act_dim * config.decoder_pop_dim]
    snn_macs = sum(i * o for i, o in zip(snn[:-1], snn[1:])) * config.spike_ts
    if config.actor == "mlp":
        snn_macs = sum(i * o for i, o in zip([obs_dim, *h][:-1], h)) + 2 * h[-1] * act_dim
        log_std_macs = 0
    else:
        ls = [obs_dim, *h, act_dim]
        log_std_macs = sum(i * o for i, o in zip(ls[:-1], ls[1:]))
    q = [obs_dim + act_dim, *h, config.n_heads]
    q_macs = sum(i * o for i, o in zip(q[:-1], q[1:]))
    actor_fwd = 2 * batch * (snn_macs + log_std_macs)
    critic_fwd = 2 * batch * q_macs * config.n_critics
    n = config.n_agents
    parts: dict[str, float] = {
        "target_actor": actor_fwd,  # selected agent on s', no gradient
        "target_critics": critic_fwd,
        "critic_step": 3 * critic_fwd,
        "actor_critics": 2 * n * critic_fwd,  # forward + input gradient, for every agent's actions
        "actors_step": 3 * n * actor_fwd,
    }
    parts["total"] = sum(parts.values())
    return parts


def random_batch(spec: SpaceSpec, batch: int, seed: int = 0, done_fraction: float = 0.0) -> dict[str, np.ndarray]:
    """A synthetic replay batch: normalised-looking observations, actions in [-1, 1]."""
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.standard_normal((batch, spec.obs_dim)).clip(-3, 3).astype(np.float32),
        "act": rng.uniform(-1, 1, (batch, spec.act_dim)).astype(np.float32),
        "rew": rng.standard_normal(batch).astype(np.float32),
        "next_obs": rng.standard_normal((batch, spec.obs_dim)).clip(-3, 3).astype(np.float32),
        "done": (rng.random(batch) < done_fraction).astype(np.float32),
    }


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_per_call(fn: Callable[[], Any], device: torch.device, repeats: int, inner: int, warmup: int = 3) -> float:
    """Median seconds per call over ``repeats`` blocks of ``inner`` calls."""
    return time_interleaved({"fn": (fn, inner)}, device, repeats, warmup)["fn"]


def time_interleaved(
    fns: dict[str, tuple[Callable[[], Any], int]], device: torch.device, repeats: int, warmup: int = 3
) -> dict[str, float]:
    """Median seconds per call of each function, timed in alternating blocks.

    Round r times one block of ``inner`` calls of every function, so a slow phase of a
    shared machine falls on all of them rather than on whichever ran during it.
    """
    for fn, _ in fns.values():
        for _ in range(warmup):
            fn()
    _sync(device)
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, (fn, inner) in fns.items():
            start = time.perf_counter()
            for _ in range(inner):
                fn()
            _sync(device)
            samples[name].append((time.perf_counter() - start) / inner)
    return {name: statistics.median(values) for name, values in samples.items()}


def matmul_peak(device: torch.device, size: int = 1024, repeats: int = 5) -> float:
    """Measured float32 matrix-product GFLOP/s at the current thread count."""
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    seconds = time_per_call(lambda: torch.mm(a, b), device, repeats, inner=10)
    return 2 * size**3 / seconds / 1e9


def acting_latency(model: Model, repeats: int = 2000) -> float:
    """Median milliseconds of one deterministic predict() for one raw observation, one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        obs = np.zeros(model.spec.obs_dim)
        for _ in range(100):
            model.predict(obs, deterministic=True)
        samples = []
        for _ in range(repeats):
            start = time.perf_counter()
            model.predict(obs, deterministic=True)
            samples.append(time.perf_counter() - start)
    finally:
        torch.set_num_threads(threads)
    return statistics.median(samples) * 1e3


def cpu_name() -> str:
    """The CPU's model name, its core count and its relevant flags (AVX2, AVX-512, AVX-512 BF16, AMX)."""
    import os

    name, flags = cpu()[0], cpu_flags()
    bf16 = "" if any("bf16" in f for f in flags) else "; no bf16 units"
    return f"{name} ({os.cpu_count()} cores; {' '.join(flags) or 'none of ' + ' '.join(CPU_FLAGS)}{bf16})"


def bench_problem(n_agents: int, quantiles: int, obs_dim: int, act_dim: int, batch: int) -> tuple[Config, SpaceSpec]:
    """The configuration and spaces the bench times."""
    levels = tuple(np.linspace(0.1, 0.9, quantiles)) if quantiles > 1 else (0.5,)
    config = Config(n_agents=n_agents, quantiles=levels, batch_size=batch, replay_size=max(batch, 1))
    return config, SpaceSpec("bench", obs_dim, act_dim, (-1.0,) * act_dim, (1.0,) * act_dim)


def time_first_update(problem: dict[str, int], backend: str, precision: str, device: str) -> float:
    """Seconds of a new model's first update in this process (compilation included, where it compiles)."""
    config, spec = bench_problem(**problem)
    runtime = Runtime(device=device, backend=backend, precision=precision)
    model = Model(spec, config, runtime.torch_device(), runtime)
    data = random_batch(spec, config.batch_size)
    start = time.perf_counter()
    model.update(data)
    _sync(model.device)
    return time.perf_counter() - start


def first_update_cold_warm(problem: dict[str, int], backend: str, precision: str, device: str) -> dict[str, float]:
    """The first update's seconds in a new process with an empty compile cache (cold), then in another (warm).

    The cache is a fresh temporary ``TORCHINDUCTOR_CACHE_DIR``, so the user's own cache is neither
    used nor touched; warm is what every later run, sweep trial or test with the same shapes pays.
    """
    times = {}
    with tempfile.TemporaryDirectory(prefix="qcsane-bench-cache-") as cache:
        env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache}
        args = json.dumps({"problem": problem, "backend": backend, "precision": precision, "device": device})
        for label in ("cold", "warm"):
            done = subprocess.run(
                [sys.executable, "-m", "qcsane.bench", args], env=env, capture_output=True, text=True, check=False
            )
            if done.returncode != 0:
                raise RuntimeError(f"first-update timing failed ({label}): {done.stderr.strip()[-500:]}")
            times[label] = float(done.stdout.strip().splitlines()[-1])
    return times


def run_bench(
    n_agents: int = 3,
    quantiles: int = 3,
    obs_dim: int = 17,
    act_dim: int = 6,
    batch: int = 256,
    device: str = "cpu",
    repeats: int = 5,
    inner: int = 10,
    backends: tuple[str, ...] = BACKENDS,
    precisions: tuple[str, ...] = ("fp32",),
    reference: bool = True,
    threads: int | None = None,
    first_update: bool = False,
) -> dict[str, Any]:
    """Time every backend x precision and the reference in one interleaved run; JSON-able result.

    Variants are named ``backend/precision``; ``speedup`` is the reference's time over each
    variant's. ``fast_path`` is the default backend in the first precision asked for (if timed).
    ``first_call_s`` is each variant's first update in this process (with the user's compile
    cache as it is); ``first_update``: also cold and warm first updates in new processes
    (:func:`first_update_cold_warm`), ``first_update_s``.
    """
    if threads:
        torch.set_num_threads(threads)
    problem = {"n_agents": n_agents, "quantiles": quantiles, "obs_dim": obs_dim, "act_dim": act_dim, "batch": batch}
    config, spec = bench_problem(**problem)
    data = random_batch(spec, batch)
    timed: dict[str, tuple[Callable[[], Any], int]] = {}
    compile_s: dict[str, float] = {}
    models: dict[str, Model] = {}
    for backend in backends:
        for precision in precisions:
            name = f"{backend}/{precision}"
            runtime = Runtime(device=device, backend=backend, precision=precision)
            model = models[name] = Model(spec, config, runtime.torch_device(), runtime)
            start = time.perf_counter()
            model.update(data)  # compiles, where the backend compiles
            compile_s[name] = time.perf_counter() - start
            timed[name] = (functools.partial(model.update, data), inner)
    first = next(iter(models.values()))
    dev = first.device
    if reference:
        ref = to_reference(Model(spec, config, Runtime(device=device).torch_device()))
        tensors = first.batch_to_tensors(data)
        timed["reference"] = (lambda: ref.update(tensors, first.draw_noise(batch)), max(1, inner // 2))
    seconds = time_interleaved(timed, dev, repeats)
    default = f"{Runtime().backend}/{precisions[0]}"
    fast = default if default in seconds else f"{backends[0]}/{precisions[0]}"
    flops = update_flops(config, obs_dim, act_dim, batch)
    result: dict[str, Any] = {
        "variants_ms_per_update": {name: sec * 1e3 for name, sec in seconds.items() if name != "reference"},
        "first_call_s": compile_s,
        "first_update_s": {
            f"{b}/{p}": first_update_cold_warm(problem, b, p, device) for b in backends for p in precisions
        }
        if first_update
        else None,
        "reference_ms_per_update": seconds["reference"] * 1e3 if reference else None,
        "speedup": {name: seconds["reference"] / sec for name, sec in seconds.items() if name != "reference"}
        if reference
        else None,
        "fast_path": fast,
        "fast_ms_per_update": seconds[fast] * 1e3,
        "precision": list(precisions),
        "gflop_per_update": flops["total"] / 1e9,
        "achieved_gflops": flops["total"] / 1e9 / seconds[fast],
        "peak_gflops": matmul_peak(dev),
        "updates_per_s": 1.0 / seconds[fast],
        "acting_latency_ms": acting_latency(first) if dev.type == "cpu" else None,
        "device": cpu_name() if dev.type == "cpu" else torch.cuda.get_device_name(dev),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "config": {
            "n_agents": n_agents,
            "quantiles": quantiles,
            "obs_dim": obs_dim,
            "act_dim": act_dim,
            "batch": batch,
        },
    }
    return result


def format_table(r: dict[str, Any]) -> str:
    fmt = lambda v, spec: "n/a" if v is None else format(v, spec)  # noqa: E731
    rows = [("device / threads / torch", f"{r['device']} / {r['threads']} / {r['torch']}")]
    for name, ms in r["variants_ms_per_update"].items():
        speedup = f", {r['speedup'][name]:.2f}x the reference" if r["speedup"] else ""
        rows.append((f"update, {name} (ms)", f"{ms:.2f}{speedup} (first call {r['first_call_s'][name]:.1f} s)"))
        if r.get("first_update_s"):
            cold, warm = r["first_update_s"][name]["cold"], r["first_update_s"][name]["warm"]
            rows.append((f"first update, {name}, new process (s)", f"{cold:.1f} cold cache, {warm:.1f} warm"))
    rows += [
        ("update, reference (ms)", fmt(r["reference_ms_per_update"], ".2f")),
        (f"updates / s ({r['fast_path']})", fmt(r["updates_per_s"], ".1f")),
        ("GFLOP per update", fmt(r["gflop_per_update"], ".3f")),
        (f"achieved GFLOP/s ({r['fast_path']})", fmt(r["achieved_gflops"], ".1f")),
        ("matmul peak GFLOP/s (fp32)", fmt(r["peak_gflops"], ".1f")),
        ("acting latency (ms, 1 thread)", fmt(r["acting_latency_ms"], ".3f")),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


if __name__ == "__main__":  # one first-update timing in a new process (first_update_cold_warm)
    _args = json.loads(sys.argv[1])
    print(time_first_update(_args["problem"], _args["backend"], _args["precision"], _args["device"]))
