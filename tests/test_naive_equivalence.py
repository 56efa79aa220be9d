"""The fast update computes the same function as the published-structure baseline in benchmarks/.

Tolerances: float64, and Adam divides by sqrt(v): where a gradient is near zero, rounding
differences of 1e-16 in it become 1e-11 in the step. A real difference moves weights by ~lr = 1e-4.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from conftest import random_batch

from qcsane.agent import QCSANE
from qcsane.config import Config

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from naive_qcsane import NaiveQCSANE  # noqa: E402


@pytest.mark.parametrize("loss", ["quantile", "mse", "tqc"])
def test_fast_update_equals_naive_update(walker_spec, loss) -> None:
    cfg = Config.preset(
        "qc-sane", critic_loss=loss, hidden_sizes=(48, 40), batch_size=24, replay_size=100, seed=2, compile=False
    )
    fast = QCSANE(walker_spec, cfg).to(torch.float64)
    fast.selected = 1
    naive = NaiveQCSANE(fast)
    for step in range(4):
        batch = random_batch(walker_spec, 24, seed=step)
        noise = fast.draw_noise(24)
        fast.update(batch, noise)
        naive.update(fast.batch_to_tensors(batch), noise)
    for i, agent in enumerate(naive.agents):
        torch.testing.assert_close(agent.layers[0].weight, fast.actor.snn[0].weight[i], rtol=1e-7, atol=1e-9)
        torch.testing.assert_close(agent.mean[0], fast.actor.encoder_mean[i], rtol=1e-7, atol=1e-9)
        torch.testing.assert_close(agent.decoder.weight[:, 0], fast.actor.decoder_weight[i], rtol=1e-7, atol=1e-9)
        torch.testing.assert_close(
            agent.log_std[0].weight, fast.actor.log_std_net.layers[0].weight[i], rtol=1e-7, atol=1e-9
        )
    for j, (q, t) in enumerate(zip(naive.critics, naive.targets)):
        for k, layer in enumerate(q[::2]):
            torch.testing.assert_close(layer.weight, fast.critic.net.layers[k].weight[j], rtol=1e-7, atol=1e-9)
            torch.testing.assert_close(
                t[::2][k].weight, fast.critic_target.net.layers[k].weight[j], rtol=1e-7, atol=1e-9
            )
