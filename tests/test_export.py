"""ONNX and NIR export, each checked by a real consumer (onnxruntime; nir + snnTorch's NIR import)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from qcsane.deploy import require
from qcsane.deploy.energy import record_observations
from qcsane.errors import QcsaneError


def with_statistics(agent):
    """A model whose normaliser has seen data (so normalisation and clipping matter)."""
    rng = np.random.default_rng(0)
    for _ in range(200):
        agent.normalizer.observe(rng.normal(0.3, [0.1, 0.5, 2.0, 0.05][: agent.spec.obs_dim]))
    return agent


@pytest.mark.parametrize("preset", ["qc-sane", "sac"])
def test_onnx_graph_acts_like_predict(tmp_path, tiny_agent, preset) -> None:
    import onnx

    from qcsane.deploy.onnx_export import export_onnx, verify_onnx

    agent = with_statistics(tiny_agent(preset, max_ep_len=60))
    agent.select([0.0, 2.0, 1.0][: agent.config.n_agents])
    path = export_onnx(agent, tmp_path / "policy.onnx")
    graph = onnx.load(str(path)).graph
    assert [i.name for i in graph.input] == ["obs"] and [o.name for o in graph.output] == ["action"]
    raw, _ = record_observations(agent, agent.env_id, agent.selected, 2, 0, raw=True)
    raw = np.concatenate([raw, raw * 50.0])  # far outside the statistics: the clipping is in the graph too
    result = verify_onnx(agent, path, raw)
    assert result["observations"] == len(raw) and result["max_abs_action_error"] < 1e-5, result
    assert result["onnx_latency_ms"] > 0 and result["predict_latency_ms"] > 0


def test_nir_graph_maps_the_neuron_and_snntorch_reproduces_it(tmp_path, tiny_agent) -> None:
    import nir

    from qcsane.deploy.nir_export import DT, export_nir, verify_nir

    agent = with_statistics(tiny_agent(max_ep_len=60))
    path = export_nir(agent, tmp_path / "actor.nir", member=1)
    graph = nir.read(str(path))
    lifs = [n for n in graph.nodes.values() if isinstance(n, nir.CubaLIF)]
    assert len(lifs) == 3 and sum(isinstance(n, nir.Affine) for n in graph.nodes.values()) == 3
    lif = lifs[0]
    np.testing.assert_allclose(1 - DT / lif.tau_syn, 0.5)  # current decay
    np.testing.assert_allclose(1 - DT / lif.tau_mem, 0.75)  # voltage decay
    np.testing.assert_allclose(lif.w_in * DT / lif.tau_syn, 1.0)
    np.testing.assert_allclose(lif.r * DT / lif.tau_mem, 1.0)
    np.testing.assert_allclose(lif.v_threshold, 0.5)
    np.testing.assert_allclose(lif.v_reset, 0.0)
    obs, _ = record_observations(agent, agent.env_id, 1, 2, 0)
    result = verify_nir(agent, path, obs, member=1)
    assert result["output_spike_agreement"] == 1.0 and result["max_abs_action_error"] < 1e-6, result
    # the check can fail: another threshold in the file changes the consumer's spikes
    for node in graph.nodes.values():
        if isinstance(node, nir.CubaLIF):
            node.v_threshold = node.v_threshold * 1.5
    nir.write(str(tmp_path / "tampered.nir"), graph)
    assert verify_nir(agent, tmp_path / "tampered.nir", obs, member=1)["output_spike_agreement"] < 1.0


def test_a_missing_consumer_says_how_to_install_it() -> None:
    with pytest.raises(QcsaneError, match=r"needs the package no_such_consumer .*pip install 'qcsane\[deploy\]'"):
        require("no_such_consumer")


@pytest.mark.slow
def test_export_command_verifies_both_formats(tmp_path, capsys, tiny_agent) -> None:
    from qcsane.cli import main

    tiny_agent(epochs=1, max_ep_len=50).learn(run_dir=tmp_path / "run", tensorboard=False)
    for fmt, name in (("onnx", "policy.onnx"), ("nir", "actor.nir")):
        argv = ["export", str(tmp_path / "run"), "--format", fmt, "--out", str(tmp_path / name), "--verify", "--json"]
        assert main(argv) == 0
        result = json.loads(capsys.readouterr().out)
        assert result["max_abs_action_error"] < 1e-5 and result["consumer"], result
        if fmt == "nir":
            assert result["output_spike_agreement"] == 1.0
        else:
            assert {"onnx_latency_ms", "predict_latency_ms"} <= set(result)
    assert (
        main(["export", str(tmp_path / "run"), "--format", "nir", "--out", str(tmp_path / "x.nir"), "--agent", "7"])
        == 2
    )
    assert "--agent must be in 0..2" in capsys.readouterr().err
