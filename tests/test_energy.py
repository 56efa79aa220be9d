"""Spike statistics and operation counts: a hand-built network whose spikes are known, and real episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from qcsane import QCSANE, Config
from qcsane.cli import main
from qcsane.deploy.energy import EnergyConstants, count_operations, energy_report, totals
from qcsane.errors import StudyError
from qcsane.nn.actors import SpikingActor
from qcsane.synapses import mlp_macs


def known_actor() -> SpikingActor:
    """1 observation, 2 encoder neurons, one hidden layer of 2, one action with 2 output neurons.

    At obs = 0: encoder neuron 0 has activity exp(0) = 1 and spikes at every step (v: 1, 1.001, ...
    each above 0.999), neuron 1's field is far away (activity 0, no spike). Hidden neuron 0 gets +10
    from encoder 0 and spikes at every step, hidden 1 gets -10 and never spikes; output 0 gets +10
    from hidden 0 (spikes at every step), output 1 gets nothing.
    """
    actor = SpikingActor(1, 1, 1, encoder_pop_dim=2, decoder_pop_dim=2, hidden_sizes=(2,), spike_ts=5).double()
    with torch.no_grad():
        actor.encoder_mean.copy_(torch.tensor([[[0.0, 100.0]]]))
        actor.encoder_std.fill_(1.0)
        hidden, out = actor.snn_layers
        hidden.weight.copy_(torch.tensor([[[10.0, 0.0], [-10.0, 0.0]]]))
        out.weight.copy_(torch.tensor([[[10.0, 0.0], [0.0, 0.0]]]))
        hidden.bias.zero_()
        out.bias.zero_()
    return actor


def test_counts_on_a_network_whose_spikes_are_known() -> None:
    trains = known_actor().numpy_policy(0).spike_trains(np.zeros((3, 1)))  # three identical actions
    assert [t.shape for t in trains] == [(2, 5, 3), (2, 5, 3), (2, 5, 3)]
    np.testing.assert_array_equal(trains[0][:, :, 0], [[1] * 5, [0] * 5])
    np.testing.assert_array_equal(trains[1][:, :, 0], [[1] * 5, [0] * 5])
    np.testing.assert_array_equal(trains[2][:, :, 0], [[1] * 5, [0] * 5])
    layers = count_operations(trains, fan_outs=[2, 2, 1])
    assert [r["name"] for r in layers] == ["encoder", "hidden0", "output"]
    assert [r["firing_rate"] for r in layers] == [0.5, 0.5, 0.5]
    assert [r["sops_per_action"] for r in layers] == [10.0, 10.0, 5.0]  # 5 spikes x fan-out
    assert [r["dense_macs_per_step"] for r in layers] == [4.0, 4.0, 2.0]  # fan-in x fan-out
    t = totals(layers, host_macs=2.0, mlp=3.0, spike_ts=5, constants=EnergyConstants(e_ac=1.0, e_mac=10.0, e_read=2.0))
    ratios = t.pop("ratios")
    assert t.pop("ratio_is").startswith("same-size MLP")
    # the memory term by hand: 25 SOPs x (1 + 2) + 2 host MACs x (10 + 2) + 430 = 529; the MLP 3 x 12 = 36
    assert (t.pop("energy_spiking_with_memory_pj"), t.pop("energy_mlp_with_memory_pj")) == (529.0, 36.0)
    assert t.pop("ratios_with_memory") == pytest.approx({"mlp_with_neurons": 36 / 529})
    headline = t.pop("headline")
    assert headline.startswith("25 synaptic events per action against the same-size MLP's 3 MACs (8.33x")
    assert f"{30 / 475:.2f}x counting arithmetic only" in headline and f"{36 / 529:.2f}x with one 2 pJ" in headline
    # by hand: 2 encoder + 4 LIF neurons, 5 steps; neurons: 2 x 4 x 5 = 40 MACs, (4 + 2) x 5 = 30 ACs = 430 pJ
    assert t == {
        "sops_per_action": 25.0,
        "host_macs_per_action": 2.0,
        "neuron_macs_per_action": 40.0,
        "neuron_acs_per_action": 30.0,
        "dense_macs_per_step": 10.0,
        "snn_dense_macs_per_action": 50.0,
        "mlp_macs_per_action": 3.0,
        "energy_spiking_pj": 25.0 + 20.0,
        "energy_spiking_with_neurons_pj": 45.0 + 430.0,
        "energy_snn_dense_pj": 520.0,
        "energy_snn_dense_with_neurons_pj": 950.0,
        "energy_mlp_pj": 30.0,
        "ratio": 30.0 / 475.0,
    }
    assert ratios == pytest.approx(
        {"snn_dense": 520 / 45, "snn_dense_with_neurons": 950 / 475, "mlp": 30 / 45, "mlp_with_neurons": 30 / 475}
    )


def test_the_mlp_baseline_of_the_issues_pendulum_actor() -> None:
    """3 observations, hidden (32, 32), 1 action: 3*32 + 32*32 + 32*1 = 1,152 MACs (against 2,314 counted once)."""
    assert mlp_macs(3, (32, 32), 1) == 1152.0


def test_report_on_real_episodes_and_refusals(tiny_agent) -> None:
    agent = tiny_agent(max_ep_len=40)
    report = energy_report(agent, agents=[0, 2], episodes=2)
    assert [a["agent"] for a in report["agents"]] == [0, 2] and report["constants"] == {
        "e_ac": 0.9,
        "e_mac": 4.6,
        "e_read": 5.0,
    }
    layers, t = report["layers"], report["totals"]
    assert [r["neurons"] for r in layers] == [40, 24, 24, 10]  # 4 obs x 10, hidden (24, 24), 1 action x 10
    assert all(0.0 <= r["firing_rate"] <= 1.0 for r in layers)
    assert t["dense_macs_per_step"] == 40 * 24 + 24 * 24 + 24 * 10 + 10
    assert (
        t["snn_dense_macs_per_action"] == 5 * t["dense_macs_per_step"]
        and t["mlp_macs_per_action"] == 4 * 24 + 24 * 24 + 24
    )
    assert t["energy_spiking_pj"] == pytest.approx(t["sops_per_action"] * 0.9 + 40 * 4.6)
    assert t["ratio"] == t["ratios"]["mlp_with_neurons"] < t["ratios"]["mlp"] < t["ratios"]["snn_dense"]
    assert report["episodes"]["count"] == 2 and report["episodes"]["actions"] >= 2
    with pytest.raises(StudyError, match="need a spiking actor"):
        energy_report(tiny_agent("sac"))


@pytest.mark.slow
def test_energy_command_writes_the_documented_json(tmp_path, capsys, tiny, cpu) -> None:
    QCSANE("InvertedPendulum-v5", Config.preset("qc-sane", **tiny(epochs=1, max_ep_len=50)), cpu).learn(
        run_dir=tmp_path / "run", tensorboard=False
    )
    raster = tmp_path / "raster.png"
    assert main(["energy", str(tmp_path / "run"), "--episodes", "1", "--json", "--raster", str(raster)]) == 0
    printed = json.loads(capsys.readouterr().out)
    written = json.loads((tmp_path / "run" / "energy.json").read_text())
    assert printed == written and raster.stat().st_size > 0
    assert set(written["totals"]) >= {"sops_per_action", "energy_spiking_pj", "energy_mlp_pj", "ratio", "ratios"}
    assert set(written["totals"]["ratios"]) == {"snn_dense", "snn_dense_with_neurons", "mlp", "mlp_with_neurons"}
    assert set(written["layers"][0]) >= {"name", "neurons", "firing_rate", "sops_per_action", "dense_macs_per_step"}
    assert {"constants", "episodes"} <= set(written)
    assert written["steps_trained"] == 150 and written["updates"] > 0  # one epoch of the tiny schedule
    assert (tmp_path / "run" / "energy_firing_rates.png").exists()
