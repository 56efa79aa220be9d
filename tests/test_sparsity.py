"""Sparse firing: the firing penalty is the reference's in every backend, its rates are the energy count's, and it
lowers firing where it is on and changes nothing where it is off (the paper's default)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import compile_failed, member_grad, train_both
from test_neurons import PlainLIF

from qcsane import QCSANE, Config, Runtime
from qcsane.deploy.energy import energy_report
from qcsane.errors import ConfigError
from qcsane.files import read_csv
from qcsane.nn.actors import SpikingActor
from qcsane.parity import to_reference
from qcsane.reference import PopSANAgent
from qcsane.synapses import sops_per_mac
from tests.test_cli import TRAIN

SMALL = dict(hidden_sizes=(48, 40), batch_size=24, replay_size=100, seed=2)
PENALTIES = [
    dict(firing_penalty="rate", firing_weight=20.0, firing_target=0.05),
    dict(firing_penalty="sops", firing_weight=20.0, firing_target=0.2),
]


def test_the_penalty_is_off_by_default_and_refused_where_it_cannot_apply() -> None:
    assert Config().firing_penalty == "off" and Config.preset("popsan").firing_penalty == "off"
    with pytest.raises(ConfigError, match="firing_penalty 'rate' needs a spiking actor .actor is 'mlp'."):
        Config.preset("sac", firing_penalty="rate")
    with pytest.raises(ConfigError, match="firing_weight must be > 0 when firing_penalty is on, got 0"):
        Config(firing_penalty="sops", firing_weight=0.0)
    with pytest.raises(ConfigError, match=r"firing_target must be in \[0, 1\) for firing_penalty 'rate', got 1"):
        Config(firing_penalty="rate", firing_target=1.0)
    with pytest.raises(ConfigError, match="firing_target must be >= 0 for firing_penalty 'sops', got -0.1"):
        Config(firing_penalty="sops", firing_target=-0.1)
    with pytest.raises(ConfigError, match="firing_penalty must be one of off, rate, sops; got 'l2'"):
        Config(firing_penalty="l2")
    assert Config(firing_penalty="sops", firing_target=1.5).firing_target == 1.5  # a ratio, not a rate


def firing_actor(neurons=None) -> SpikingActor:
    torch.manual_seed(3)
    kwargs = {} if neurons is None else {"neurons": neurons}
    actor = SpikingActor(3, 5, 2, hidden_sizes=(16, 12), rate_grad=True, **kwargs)
    actor = actor.double()
    with torch.no_grad():
        for p in actor.snn.parameters():
            p.mul_(3.0)
    return actor


@pytest.mark.parametrize("path", ["fused", "autograd"])  # compiled kernels: the compiled-update test below
def test_every_populations_rate_has_the_stepwise_references_gradient(path) -> None:
    """d/dtheta of sum(rates x u) + sum(output x v): the rates' own gradient, through every layer and the encoder."""
    actor = firing_actor(PlainLIF() if path == "autograd" else None)
    config = Config(hidden_sizes=(16, 12), activation="selu")
    obs = torch.randn(3, 8, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    upstream = torch.randn(3, 8, 20, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    on_rates = torch.randn(3, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(6)) * 50
    out = actor.output_rates(obs)
    rates = actor.population_rates
    assert rates is not None and rates.shape == (3, 4) and rates.requires_grad
    ((out * upstream).sum() + (rates * on_rates).sum()).backward()
    assert 0.05 < float(rates[:, 1:].detach().mean()) < 0.95, "the test needs neurons that fire and ones that don't"
    for m in range(3):
        agent = PopSANAgent(5, 2, config, 1.0).double()
        agent.load_state_dict(actor.member_state(m))
        ((agent.output_rates(obs[m]) * upstream[m]).sum() + (agent.population_rates * on_rates[m]).sum()).backward()
        torch.testing.assert_close(rates[m].detach(), agent.population_rates.detach(), rtol=1e-12, atol=1e-12)
        for name, p in agent.named_parameters():
            if name.startswith(("log_std", "decoder")):  # not on the path to the rates
                continue
            torch.testing.assert_close(member_grad(actor, m, name), p.grad, rtol=1e-9, atol=1e-12, msg=name)


def test_the_rates_gradient_is_not_the_outputs_alone() -> None:
    """The comparison above can fail: without the rates' term the gradients differ (and without rate_grad, none)."""
    actor = firing_actor()
    obs = torch.randn(3, 8, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    actor.output_rates(obs)
    assert actor.population_rates is not None
    actor.population_rates.sum().backward()
    grad = actor.snn_layers[0].weight.grad
    assert grad is not None and float(grad.abs().sum()) > 0
    plain = SpikingActor(3, 5, 2, hidden_sizes=(16, 12)).double()
    plain.output_rates(obs)
    assert plain.population_rates is not None and not plain.population_rates.requires_grad


@pytest.mark.parametrize("preset", ["qc-sane", "popsan"])
@pytest.mark.parametrize("penalty", PENALTIES, ids=["rate", "sops"])
def test_the_penalised_update_equals_the_reference_update(walker_spec, batch, cpu, preset, penalty) -> None:
    model = QCSANE(walker_spec, Config.preset(preset, **SMALL, **penalty), cpu).to(torch.float64)
    model.selected = model.config.n_agents - 1
    ref = to_reference(model)
    train_both(model, ref, batch)
    stats = model.update(batch(walker_spec, 24, seed=9), model.draw_noise(24))
    assert float(stats["firing_penalty"]) > 0, "the penalty was active: its hinge above the target"


@pytest.mark.parametrize("change", [dict(firing_target=0.1), dict(firing_weight=10.0), dict(firing_penalty="sops")])
def test_a_wrong_penalty_in_one_of_the_two_is_caught(walker_spec, batch, cpu, change) -> None:
    model = QCSANE(walker_spec, Config.preset("qc-sane", **SMALL, **PENALTIES[0]), cpu).to(torch.float64)
    ref = to_reference(model)
    ref.config = ref.config.replace(**change)
    with pytest.raises(AssertionError):
        train_both(model, ref, batch)


def parameter_step(walker_spec, batch, runtime: Runtime, dtype: torch.dtype = torch.float64, **config) -> torch.Tensor:
    """Every actor parameter's change in two updates from the same start."""
    model = QCSANE(walker_spec, Config.preset("qc-sane", **SMALL, **config), runtime)
    model = model.to(dtype) if dtype != torch.float32 else model
    before = torch.cat([p.detach().flatten().clone() for p in model.actor_params])
    for step in range(2):
        torch.manual_seed(step)
        model.update(batch(walker_spec, 24, seed=step), model.draw_noise(24))
    return torch.cat([p.detach().flatten() for p in model.actor_params]) - before


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["compiled", "compiled-update"])
def test_the_compiled_backends_take_the_penalised_step_of_the_stacked_one(walker_spec, batch, backend) -> None:
    """compiled: compiled kernels around the counts' eager backward; compiled-update: all of it under
    torch.compile. float64, the stacked backend's step."""
    stacked = parameter_step(walker_spec, batch, Runtime("cpu", "stacked"), **PENALTIES[1])
    compiled = parameter_step(walker_spec, batch, Runtime("cpu", backend), **PENALTIES[1])
    torch.testing.assert_close(compiled, stacked, rtol=1e-7, atol=1e-9)
    assert not compile_failed()


def test_bf16_takes_the_penalised_step_of_fp32_within_its_rounding(walker_spec, batch) -> None:
    """As the unpenalised bf16 step (tests/test_precision.py): rounding flips a few signs of Adam's first steps,
    whereas the penalty itself moves the step by far more (a bf16 path that dropped it would fail)."""
    f32 = Runtime("cpu", "stacked", "fp32")
    fp32 = parameter_step(walker_spec, batch, f32, torch.float32, **PENALTIES[1])
    bf16 = parameter_step(walker_spec, batch, Runtime("cpu", "stacked", "bf16"), torch.float32, **PENALTIES[1])
    off = parameter_step(walker_spec, batch, f32, torch.float32)
    rounding = float((bf16 - fp32).norm() / fp32.norm())
    penalty = float((off - fp32).norm() / fp32.norm())
    assert 0.0 < rounding < 0.3 and penalty > 2 * rounding, (rounding, penalty)


def test_off_is_the_paper_update_bit_for_bit(walker_spec, batch, cpu) -> None:
    """The default adds nothing: the update of a config without the fields' effect (target far above any rate)."""
    off = parameter_step(walker_spec, batch, cpu)
    idle = parameter_step(walker_spec, batch, cpu, firing_penalty="sops", firing_target=1e6)
    assert torch.equal(off, idle)
    assert not torch.equal(off, parameter_step(walker_spec, batch, cpu, **PENALTIES[1]))


def test_a_strong_penalty_lowers_every_populations_rate(walker_spec, batch, cpu) -> None:
    """Forty updates at a high learning rate: the penalised actor fires less than the free one, population by
    population, on a batch it was not trained on."""
    rates = {}
    for name, penalty in (("off", {}), ("rate", dict(firing_penalty="rate", firing_weight=100.0))):
        config = Config.preset("popsan", **{**SMALL, "actor_lr": 3e-3}, **penalty)
        model = QCSANE(walker_spec, config, cpu)
        for step in range(40):
            model.update(batch(walker_spec, 24, seed=step))
        with torch.no_grad():
            model.actor(torch.as_tensor(batch(walker_spec, 256, seed=99)["obs"]))
        assert model.actor.population_rates is not None
        rates[name] = model.actor.population_rates[0]
    assert bool((rates["rate"] < 0.8 * rates["off"]).all()), rates


def test_sops_weights_give_the_energy_counts_ratio(tiny) -> None:
    """sum_p w_p r_p over the rates ``qcsane energy`` measures is its SOPs over the MLP's MACs: one count."""
    config = Config.preset("popsan", **tiny())
    model = QCSANE("InvertedPendulum-v5", config, Runtime("cpu", "stacked"))
    report = energy_report(model, gym.make("InvertedPendulum-v5"), episodes=1)
    rates = np.array([layer["firing_rate"] for layer in report["layers"]])
    weights = np.array(sops_per_mac(model.spec.obs_dim, model.spec.act_dim, config))
    totals = report["totals"]
    assert rates.sum() > 0
    assert float(rates @ weights) == pytest.approx(totals["sops_per_action"] / totals["mlp_macs_per_action"])


def test_a_penalised_run_logs_every_populations_rate_and_the_penalty(tmp_path) -> None:
    """From the command line: the rates of every population, SOPs per MLP MAC and the penalty each epoch, plotted."""
    from qcsane.cli import main

    run = tmp_path / "sweep" / "InvertedPendulum-v5" / "popsan" / "seed0"
    flags = ["--firing-penalty", "sops", "--firing-weight", "5", "--firing-target", "0.1", "--out", str(run)]
    assert main([*TRAIN, *flags]) == 0
    rows = read_csv(run / "metrics.csv")
    assert len(rows) == 2
    for column in ("firing_rate_encoder", "firing_rate_layer0", "firing_rate_layer1", "firing_rate_layer2"):
        assert 0.0 < float(rows[-1][column]) <= 1.0, column
    assert float(rows[-1]["sops_per_mac"]) > 0 and float(rows[-1]["firing_penalty"]) >= 0
    figure = tmp_path / "sops.png"
    assert main(["plot", "curves", str(tmp_path / "sweep"), "--metric", "sops_per_mac", "--out", str(figure)]) == 0
    assert "sops_per_mac" in (tmp_path / "sops.csv").read_text() or (tmp_path / "sops.csv").stat().st_size > 0


def test_the_logged_rates_are_the_mean_of_every_agents_spikes_to_the_last_bit(walker_spec, batch, cpu) -> None:
    """metrics.csv's rates as qcsane logged them before the counts (the mean over every agent's spikes at once):
    a rerun of an older run reproduces its rate columns bit for bit (``qcsane reproduce``)."""
    from helpers import encoder_spikes

    from qcsane.fast.spiking import lif_forward
    from qcsane.neurons import NEURONS

    model = QCSANE(walker_spec, Config.preset("qc-sane", hidden_sizes=(64, 64), batch_size=256, seed=1), cpu)
    data = batch(walker_spec, 256, seed=3)
    obs = torch.as_tensor(data["obs"]).expand(3, -1, -1)
    x = encoder_spikes(model.actor, obs)
    want = [x.mean()]
    for layer in model.actor.snn_layers:
        n, T, B, K = x.shape
        with torch.no_grad():
            syn = torch.bmm(x.reshape(n, T * B, K), layer.weight.transpose(1, 2)).view(n, T, B, -1)
            x = lif_forward(False, syn, layer.bias, NEURONS)[0]
        want.append(x.mean())
    stats = model.update(data)
    got = [stats["firing_rate_encoder"], *(stats[f"firing_rate_layer{i}"] for i in range(3))]
    assert [float(g) for g in got] == [float(w) for w in want]
