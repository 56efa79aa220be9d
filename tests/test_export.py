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


def host_loop(folder, monkeypatch) -> dict:
    """docs/deploy.md's host loop, executed as written in ``folder`` (its actor.nir and actor.host.json)."""
    import re
    from pathlib import Path

    doc = (Path(__file__).parents[1] / "docs" / "deploy.md").read_text()
    code = re.search(r"<!-- host-loop -->\n```python\n(.*?)```", doc, re.S)
    assert code is not None, "docs/deploy.md lost its host loop"
    monkeypatch.chdir(folder)
    scope: dict = {}
    exec(code.group(1), scope)
    return scope


@pytest.mark.slow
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


def onnx_session(path):
    ort = require("onnxruntime")
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["qc-sane", "sac"])
def test_an_onnx_file_copied_alone_loads_says_what_it_is_and_answers_nan_to_nan(tmp_path, tiny_agent, preset) -> None:
    import shutil

    import onnx

    from qcsane import __version__
    from qcsane.deploy.onnx_export import export_onnx

    agent = with_statistics(tiny_agent(preset, max_ep_len=60))
    agent.select([0.0, 2.0, 1.0][: agent.config.n_agents])
    agent.steps_trained = 1234
    export_onnx(agent, tmp_path / "out" / "policy.onnx")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["policy.onnx"]  # no sidecar, no temporary
    (tmp_path / "alone").mkdir()
    copy = shutil.copy(tmp_path / "out" / "policy.onnx", tmp_path / "alone" / "robot.onnx")
    meta = {p.key: p.value for p in onnx.load(copy).metadata_props}
    assert meta["qcsane_version"] == __version__ and meta["env_id"] == "InvertedPendulum-v5"
    assert (meta["obs_dim"], meta["act_dim"], meta["agent"], meta["steps_trained"]) == (
        "4",
        "1",
        str(agent.selected),
        "1234",
    )
    assert json.loads(meta["action_low"]) == [-3.0] and json.loads(meta["action_high"]) == [3.0]
    obs = np.random.default_rng(1).normal(0, 2, (64, 4)).astype(np.float32)
    got = onnx_session(copy).run(["action"], {"obs": obs})[0]
    np.testing.assert_allclose(got, agent.predict(obs.astype(np.float64), deterministic=True)[0], atol=1e-5)
    broken = obs[:4].copy()
    broken[0, 2], broken[1, 0], broken[2, 3] = np.nan, np.inf, -np.inf
    out = onnx_session(copy).run(["action"], {"obs": broken})[0]
    assert np.isnan(out[:3]).all() and np.isfinite(out[3]).all()
    np.testing.assert_allclose(out[3], got[3], atol=1e-6)  # a broken row leaves the others alone


@pytest.mark.slow
def test_onnx_answers_in_the_envs_own_units_on_an_asymmetric_box(tmp_path, user_envs, tiny_agent) -> None:
    from qcsane.deploy.onnx_export import export_onnx

    agent = with_statistics(tiny_agent("sac", env=f"{user_envs}:Asymmetric-v0", max_ep_len=40))
    obs = np.random.default_rng(0).standard_normal((128, 2)).astype(np.float32) * 3
    got = onnx_session(export_onnx(agent, tmp_path / "p.onnx")).run(["action"], {"obs": obs})[0]
    want = agent.predict(obs.astype(np.float64), deterministic=True)[0]
    assert got[:, 1].min() >= 0.0 and got[:, 0].min() >= -2.0 and got.max() <= 2.0
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_nir_graph_maps_the_neuron_states_its_conventions_and_snntorch_reproduces_it(tmp_path, tiny_agent) -> None:
    import nir

    from qcsane.deploy.nir_export import DT, export_nir, verify_nir

    agent = with_statistics(tiny_agent(max_ep_len=60))
    path = export_nir(agent, tmp_path / "actor.nir", member=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["actor.host.json", "actor.nir"]
    graph = nir.read(str(path))
    lifs = [n for n in graph.nodes.values() if isinstance(n, nir.CubaLIF)]
    assert len(lifs) == 3 and sum(isinstance(n, nir.Affine) for n in graph.nodes.values()) == 4  # + the decoder
    lif = lifs[0]
    np.testing.assert_allclose(1 - DT / lif.tau_syn, 0.5)  # current decay
    np.testing.assert_allclose(1 - DT / lif.tau_mem, 0.75)  # voltage decay
    np.testing.assert_allclose(lif.w_in * DT / lif.tau_syn, 1.0)
    np.testing.assert_allclose(lif.r * DT / lif.tau_mem, 1.0)
    np.testing.assert_allclose(lif.v_threshold, 0.5)
    np.testing.assert_allclose(lif.v_reset, 0.0)
    meta = graph.metadata
    assert float(meta["dt"]) == DT and int(meta["spike_ts"]) == 5 and int(meta["agent"]) == 1
    assert "[4 * 10]" in meta["input_layout"] and "[1]" in meta["output_layout"]
    assert {"update_order", "reset_per_action", "spike_amplitude", "host_part"} <= set(meta)
    obs, _ = record_observations(agent, agent.env_id, 1, 2, 0)
    result = verify_nir(agent, path, obs, member=1)
    assert result["actions_within_1e-5"] == 1.0 and result["max_abs_action_error"] < 1e-6, result
    # the check can fail: another threshold in the file changes the consumer's spikes
    for node in graph.nodes.values():
        if isinstance(node, nir.CubaLIF):
            node.v_threshold = node.v_threshold * 1.5
    nir.write(str(tmp_path / "tampered.nir"), graph)
    assert verify_nir(agent, tmp_path / "tampered.nir", obs, member=1)["actions_within_1e-5"] < 1.0


def test_the_documented_host_loop_runs_the_exported_files_as_predict_does(tmp_path, tiny_agent, monkeypatch) -> None:
    """docs/deploy.md's host loop, executed as written on the two exported files alone (NumPy and nir)."""

    from qcsane.deploy.nir_export import export_nir

    agent = with_statistics(tiny_agent(max_ep_len=60))
    agent.select([0.0, 2.0, 1.0])
    export_nir(agent, tmp_path / "actor.nir")
    scope = host_loop(tmp_path, monkeypatch)
    raw, _ = record_observations(agent, agent.env_id, agent.selected, 2, 0, raw=True)
    want = agent.predict(raw, deterministic=True)[0]
    got = np.array([scope["act"](o) for o in raw])
    assert np.abs(got - want).max() < 1e-5
    # and it is the selected agent's function, not any agent's
    other = agent.act(agent.normalizer.normalize(raw), deterministic=True, agent=0)
    assert np.abs(got - other).max() > 1e-3
    # the invalid-input rule of the files: NaN in, NaN out (as ONNX), never a finite action
    assert np.isnan(scope["act"](np.full(raw.shape[1], np.nan))).all()
    assert "invalid_input" in json.loads((tmp_path / "actor.host.json").read_text())
    # the loop reads dt from the file: the same file with another dt gives other actions
    import nir

    graph = nir.read(str(tmp_path / "actor.nir"))
    assert graph.metadata["integration"].startswith("forward Euler") and graph.metadata["current_decay"] == 0.5
    graph.metadata["dt"] = 1e-3
    nir.write(str(tmp_path / "actor.nir"), graph)
    scope = host_loop(tmp_path, monkeypatch)
    assert np.abs(np.array([scope["act"](o) for o in raw]) - want).max() > 1e-2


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
            assert result["actions_within_1e-5"] == 1.0
        else:
            assert {"onnx_latency_ms", "predict_latency_ms"} <= set(result)
    assert (
        main(["export", str(tmp_path / "run"), "--format", "nir", "--out", str(tmp_path / "x.nir"), "--agent", "7"])
        == 2
    )
    assert "agent must be in 0..2" in capsys.readouterr().err
    argv = ["export", str(tmp_path / "run"), "--format", "nir", "--out", str(tmp_path / "b/"), "--bias", "neuron"]
    assert main(argv + ["--verify", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["actions_within_1e-5"] == 1.0
    assert main(argv[:3] + ["onnx"] + argv[4:]) == 2
    assert "--bias neuron is for --format nir" in capsys.readouterr().err


@pytest.mark.parametrize("preset", ["qc-sane", "sac"])
def test_quantized_weights_are_integers_times_one_scale_per_layer_and_agent(tiny_agent, preset) -> None:
    import torch

    from qcsane.deploy.quantize import _pairs, quantize_actor

    agent = with_statistics(tiny_agent(preset, max_ep_len=60))
    z = agent.normalizer.normalize(np.random.default_rng(0).normal(size=(16, agent.spec.obs_dim)))
    before = {n: p.detach().clone() for n, p in agent.actor.named_parameters()}
    fp32 = agent.act(z, deterministic=True)
    scheme = quantize_actor(agent, "int8")
    params = dict(agent.actor.named_parameters())
    for (weight, bias), scales in zip(_pairs(agent), scheme["scales"].values()):
        scale = torch.tensor(scales, dtype=params[weight].dtype).view(-1, *([1] * (params[weight].dim() - 1)))
        ints = params[weight].detach() / scale
        assert torch.allclose(ints, ints.round(), atol=1e-4) and ints.abs().max() <= 127 + 1e-4
        assert ints.abs().amax(dim=tuple(range(1, ints.dim()))).round().eq(127).all()  # the largest weight is +-127
        assert (params[weight].detach() - before[weight]).abs().max() <= scale.max() / 2 + 1e-7
        bias_ints = params[bias].detach() / scale.view(-1, *([1] * (params[bias].dim() - 1)))
        assert torch.allclose(bias_ints, bias_ints.round(), atol=1e-3)
    assert agent.actor.encoder_mean.equal(before["encoder_mean"]) if preset == "qc-sane" else True  # host: float
    int8 = agent.act(z, deterministic=True)
    assert 0 < np.abs(int8 - fp32).max() < 0.5  # moved, not destroyed
    assert agent.quantization is scheme and scheme["bits"] == 8


def test_a_quantized_export_carries_its_values_and_scales(tmp_path, tiny_agent) -> None:
    import nir

    from qcsane.deploy.nir_export import export_nir
    from qcsane.deploy.quantize import quantize_actor

    agent = with_statistics(tiny_agent(max_ep_len=60))
    scheme = quantize_actor(agent, "int8")
    export_nir(agent, tmp_path / "actor.nir")
    graph = nir.read(str(tmp_path / "actor.nir"))
    recorded = json.loads(graph.metadata["quantization"])
    assert recorded["scales"] == scheme["scales"] and recorded["bits"] == 8
    scale = recorded["scales"]["snn.0"][agent.selected]
    ints = np.asarray(graph.nodes["hidden0.synapse"].weight, dtype=np.float64) / scale
    assert np.allclose(ints, np.round(ints), atol=1e-3) and np.abs(ints).max() <= 127.001
    host = json.loads((tmp_path / "actor.host.json").read_text())
    assert json.loads(host["quantization"])["format"] == "int8"


def test_fixed_point_neuron_state_rounds_and_saturates_and_every_path_applies_it(tiny_agent) -> None:
    from qcsane.deploy.quantize import FixedPointLIF, quantize_state

    agent = with_statistics(tiny_agent(max_ep_len=60))
    z = agent.normalizer.normalize(np.random.default_rng(0).normal(size=(16, agent.spec.obs_dim)))
    exact = agent.act(z, deterministic=True)
    register = FixedPointLIF(bits=8, frac=4).register
    np.testing.assert_array_equal(
        register(np.array([0.03, 0.04, -0.5, 100.0, -100.0])), [0.0, 0.0625, -0.5, 7.9375, -8]
    )
    record = quantize_state(agent, 32, 20)  # a fine grid: the function barely moves
    assert record["state"].startswith("current and voltage in signed fixed point Q11.20 (32 bits)")
    np.testing.assert_allclose(agent.act(z, deterministic=True), exact, atol=1e-3)
    quantize_state(agent, 4, 1)  # a coarse one (resolution 0.5, range [-4, 3.5]): it does
    coarse = agent.act(z, deterministic=True)
    assert np.abs(coarse - exact).max() > 1e-3
    numpy_path = agent.actor.numpy_policy(agent.selected).act(z.astype(np.float32))
    np.testing.assert_allclose(numpy_path, coarse, atol=1e-5)  # acting on NumPy holds the same registers
    assert agent.quantization is not None and agent.quantization["state_bits"] == 4


@pytest.mark.parametrize("quantize", [False, True])
def test_bias_neurons_leave_every_affine_bias_zero_and_act_as_predict(tmp_path, tiny_agent, monkeypatch, quantize):
    """--bias neuron: biases become weights from always-on units; the documented host loop acts as predict."""

    import nir
    import torch

    from qcsane.deploy.nir_export import export_nir
    from qcsane.deploy.quantize import quantize_actor

    agent = with_statistics(tiny_agent(max_ep_len=60))
    with torch.no_grad():  # biases beyond the largest weight: a quantised layer needs several bias columns
        for name, param in agent.actor.named_parameters():
            if name.endswith("bias"):
                param.add_(torch.randn_like(param, generator=torch.Generator().manual_seed(1)))
    if quantize:
        quantize_actor(agent, "int8")
    else:
        agent.policy.updated()
    export_nir(agent, tmp_path / "affine" / "actor.nir")
    export_nir(agent, tmp_path / "actor.nir", bias="neuron")
    graph, plain = nir.read(str(tmp_path / "actor.nir")), nir.read(str(tmp_path / "affine" / "actor.nir"))
    affine = [n for n in graph.nodes if isinstance(graph.nodes[n], nir.Affine)]
    assert all(not np.asarray(graph.nodes[n].bias).any() for n in affine)
    for n in affine if quantize else []:  # every weight within the layer's range: on its int8 grid
        largest = np.abs(plain.nodes[n].weight).max()
        assert np.abs(graph.nodes[n].weight).max() <= largest * (1 + 1e-6)
    inputs = int(graph.metadata["bias_inputs"])
    assert (inputs > 1) == quantize and json.loads((tmp_path / "actor.host.json").read_text())["bias_inputs"] == inputs
    scope = host_loop(tmp_path, monkeypatch)
    raw, _ = record_observations(agent, agent.env_id, agent.selected, 2, 0, raw=True)
    want = agent.predict(raw, deterministic=True)[0]
    assert np.abs(np.array([scope["act"](o) for o in raw]) - want).max() < 1e-5


def test_always_on_units_clearly_exceed_the_threshold_where_float_division_rounds_down() -> None:
    from qcsane.deploy.nir_export import _above

    for weight in (0.1, 0.05, 0.25, 0.5, 0.004, 1.0):  # 0.5 // 0.1 is 4.0 in floats, and 5 x 0.1 is not above 0.5
        count = _above(0.5, weight)
        assert count * weight > 0.5 and (count - 1) * weight <= 0.5 * (1 + 1e-5)
        assert (np.float32(weight) * np.ones(count, np.float32)).sum(dtype=np.float32) > np.float32(0.5)
