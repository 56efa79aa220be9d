"""On a CUDA device: the update equals the CPU's, every backend and precision runs, acting mirrors the weights.

Skipped where torch sees no GPU (this project's CPU machines); ``scripts/gpu_check.sh`` runs
them on a GPU machine.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from qcsane import QCSANE, Config, Runtime

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
CONFIG = Config(hidden_sizes=(64, 64), batch_size=32, replay_size=64, seed=3)


def test_cuda_update_equals_the_cpu_update(walker_spec, batch) -> None:
    cpu = QCSANE(walker_spec, CONFIG, Runtime("cpu", "stacked")).to(torch.float64)
    gpu = QCSANE(walker_spec, CONFIG, Runtime("cuda", "stacked")).to(torch.float64)
    gpu.load_model_state(cpu.model_state())
    for step in range(2):
        data, noise = batch(walker_spec, 32, seed=step), cpu.draw_noise(32)
        cpu.update(data, noise)
        gpu.update(data, {k: v.cuda() for k, v in noise.items()})
    for p, q in zip(cpu.actor.parameters(), gpu.actor.parameters()):
        torch.testing.assert_close(p, q.cpu(), rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("backend", ["stacked", "compiled", "compiled-update"])
@pytest.mark.parametrize("precision", ["fp32", "tf32", "bf16"])
def test_every_backend_and_precision_trains_on_cuda(walker_spec, batch, backend, precision) -> None:
    model = QCSANE(walker_spec, CONFIG, Runtime("cuda", backend, precision))
    for step in range(3):
        stats = model.update(batch(walker_spec, 32, seed=step))
    assert all(torch.isfinite(v).item() for v in stats.values())


def test_acting_from_the_cpu_mirror_equals_acting_on_the_device(walker_spec, batch) -> None:
    model = QCSANE(walker_spec, CONFIG, Runtime("cuda", "stacked"))
    obs = np.random.default_rng(0).standard_normal((4, walker_spec.obs_dim)).astype(np.float32).clip(-3, 3)
    for _ in range(3):
        model.update(batch(walker_spec, 32))
        np.testing.assert_allclose(model.act_fast(obs, True), model.act(obs, True), rtol=1e-4, atol=1e-5)
