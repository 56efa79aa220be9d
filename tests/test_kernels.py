"""The fused kernels and hand-written backwards compute what autograd computes through plain torch ops."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from helpers import compile_failed, encoder_spikes, member_grad

from qcsane import QCSANE, Config
from qcsane.accelerate import set_mode
from qcsane.envs import SpaceSpec
from qcsane.fast import kernels, spiking
from qcsane.fast.dense import dense_layer
from qcsane.fast.mode import Mode, update_scope
from qcsane.fast.spiking import encoder_step_weights
from qcsane.neurons import NEURONS, receptive_fields
from qcsane.nn.actors import SpikingActor
from qcsane.reference.update import PopSANAgent, PseudoEncoderSpike
from qcsane.runtime import Runtime

COMPILE = [False, pytest.param(True, marks=pytest.mark.slow)]


def _stack(seed: int, members: int = 3, rows: int = 40, fan_in: int = 12, fan_out: int = 9):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(members, rows, fan_in, generator=g, dtype=torch.float64, requires_grad=True)
    w = (0.5 * torch.randn(members, fan_out, fan_in, generator=g, dtype=torch.float64)).requires_grad_()
    b = torch.randn(members, fan_out, generator=g, dtype=torch.float64, requires_grad=True)
    return x, w, b


@pytest.mark.parametrize("activation", ["selu", "relu"])
@pytest.mark.parametrize("compiled", COMPILE)
def test_dense_layer_matches_autograd(activation, compiled) -> None:
    x, w, b = _stack(0)
    reference = {"selu": F.selu, "relu": F.relu}[activation](torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2)))
    upstream = torch.randn_like(reference)
    expected = torch.autograd.grad(reference, (x, w, b), upstream)
    out = dense_layer(x, w, b, activation, Mode(compiled=compiled))
    got = torch.autograd.grad(out, (x, w, b), upstream)
    torch.testing.assert_close(out, reference, rtol=1e-12, atol=1e-12)
    for name, g, e in zip(("x", "weight", "bias"), got, expected):
        torch.testing.assert_close(g, e, rtol=1e-11, atol=1e-12, msg=name)
    with torch.no_grad():
        torch.testing.assert_close(
            dense_layer(x, w, b, activation, Mode(compiled=compiled)), reference, rtol=1e-12, atol=1e-12
        )


def test_dense_layer_refuses_an_unknown_activation() -> None:
    x, w, b = _stack(1)
    with pytest.raises(ValueError, match="unknown activation 'tanh'"):
        dense_layer(x, w, b, "tanh")


def test_encoder_step_weights_sum_the_adjoint_recurrence() -> None:
    """d(sum_t G_t . s_t)/da through the stepwise straight-through encoder is sum_t w_t G_t."""
    act = torch.rand(2, 5, 7, dtype=torch.float64, requires_grad=True)
    volt, spikes = torch.zeros_like(act), []
    for _ in range(6):  # the published recurrence, autograd through the reference's pseudo-spike
        volt = volt + act
        spikes.append(PseudoEncoderSpike.apply(volt))
        volt = volt - spikes[-1] * NEURONS.encoder_threshold
    upstream = torch.randn(6, 2, 5, 7, dtype=torch.float64)
    (grad,) = torch.autograd.grad(torch.stack(spikes), act, upstream)
    weights = torch.tensor(encoder_step_weights(6, NEURONS.encoder_threshold), dtype=torch.float64)
    torch.testing.assert_close(grad, (upstream * weights.view(-1, 1, 1, 1)).sum(0), rtol=1e-13, atol=1e-13)


def reference_agents(actor: SpikingActor) -> list[PopSANAgent]:
    config = Config(hidden_sizes=tuple(layer.bias.shape[1] for layer in actor.snn_layers[:-1]), activation="selu")
    agents = []
    for m in range(actor.members):
        agent = PopSANAgent(actor.obs_dim, actor.act_dim, config, 1.0).double()
        agent.load_state_dict(actor.member_state(m))
        agents.append(agent)
    return agents


@pytest.mark.parametrize("compiled", COMPILE)
def test_layerwise_mean_path_gradients_match_the_stepwise_reference(compiled) -> None:
    """Every parameter's gradient, 3 agents, firing-heavy weights (float64, so no spike flips)."""
    torch.manual_seed(3)
    fast = set_mode(SpikingActor(3, 5, 2, hidden_sizes=(16, 12)), Mode(compiled=compiled)).double()
    with torch.no_grad():
        for p in fast.snn.parameters():
            p.mul_(3.0)
    agents = reference_agents(fast)
    obs = torch.randn(3, 8, 5, dtype=torch.float64)
    upstream = torch.randn(3, 8, 20, dtype=torch.float64)
    (fast.output_rates(obs) * upstream).sum().backward()
    assert 0.05 < float(fast.population_rates[:, 1].mean()) < 0.95, (
        "the test needs neurons that fire and ones that don't"
    )
    for m, agent in enumerate(agents):
        (agent.output_rates(obs[m]) * upstream[m]).sum().backward()
        for name, p in agent.named_parameters():
            if name.startswith(("log_std", "decoder")):  # not on the path to the rates
                continue
            torch.testing.assert_close(member_grad(fast, m, name), p.grad, rtol=1e-9, atol=1e-12, msg=name)


def test_receptive_fields_and_encoder_agree_with_the_reference() -> None:
    actor = SpikingActor(2, 4, 1, hidden_sizes=(8,)).double()
    obs = torch.randn(2, 6, 4, dtype=torch.float64)
    spikes = encoder_spikes(actor, obs)
    for m, agent in enumerate(reference_agents(actor)):
        torch.testing.assert_close(spikes[m], torch.stack(agent.encode(obs[m])).detach())
    assert receptive_fields(obs, actor.encoder_mean, actor.encoder_std).shape == (2, 6, 40)


def test_update_scope_compiles_passes_without_gradient(monkeypatch) -> None:
    """Passes without gradient use eager kernels unless inside the update's scope (then restored)."""
    calls: list[tuple[str, bool]] = []
    real = kernels.Kernel.__call__

    def spy(self, compiled, *args):
        calls.append((self.__name__, compiled))
        return real(self, False, *args)

    monkeypatch.setattr(kernels.Kernel, "__call__", spy)
    actor = set_mode(SpikingActor(1, 3, 1, hidden_sizes=(8,)), Mode(compiled=True))
    obs = torch.randn(1, 2, 3)
    with torch.no_grad():
        actor(obs)
        assert calls and not any(c for _, c in calls)
        calls.clear()
        with update_scope():
            actor(obs)
        assert calls and all(c for _, c in calls)
        calls.clear()
        actor(obs)
        assert not any(c for _, c in calls)


def test_a_failing_compiler_warns_once_and_falls_back_to_eager(monkeypatch) -> None:
    def broken(fn, **kwargs):
        def call(*args):
            raise RuntimeError("no C++ compiler")

        return call

    for k in kernels.KERNELS:
        monkeypatch.setattr(k, "compiled_fn", None)
        monkeypatch.setattr(k, "failed", False)
    monkeypatch.setattr(kernels, "_warned", False)
    monkeypatch.setattr(torch, "compile", broken)
    syn, bias = torch.randn(1, 3, 4, 5), torch.randn(1, 5)
    with pytest.warns(UserWarning, match="no C.. compiler"):
        spikes = spiking.lif_spikes(True, syn, bias, NEURONS)
    assert compile_failed()
    torch.testing.assert_close(spikes, spiking.lif_spikes.fn(syn, bias, NEURONS))
    import warnings

    from qcsane.fast.dense import bias_relu

    with warnings.catch_warnings():  # once per process, not per kernel or call
        warnings.simplefilter("error")
        spiking.lif_spikes(True, syn, bias, NEURONS)
        bias_relu(True, syn[0], bias)


@pytest.mark.slow
def test_compiled_kernels_serve_many_shapes_without_recompiling_each() -> None:
    """Agents of different sizes in one process (a sweep) share the kernels' compiled graphs.

    torch.compile stops compiling a function after 8 graphs (then qcsane runs that kernel
    eagerly): after the first agent, other ensemble, layer and batch sizes add no graph.
    """
    from torch._dynamo.eval_frame import _debug_get_cache_entry_list

    spec = SpaceSpec("test", 5, 2, (-1.0,) * 2, (1.0,) * 2)

    def graphs() -> dict[str, int]:
        return {
            k.__name__: len(_debug_get_cache_entry_list(k.fn.__code__))
            for k in kernels.KERNELS
            if k.compiled_fn is not None
        }

    counts = []
    for n, hidden, batch in [(2, (12, 10), 8), (3, (16, 11), 12), (4, (9, 7), 6)]:
        config = Config(n_agents=n, hidden_sizes=hidden, batch_size=batch, replay_size=64)
        agent = QCSANE(spec, config, Runtime(device="cpu", backend="compiled"))
        rng = torch.Generator().manual_seed(n)
        agent.update(
            {
                "obs": torch.randn(batch, 5, generator=rng),
                "act": torch.rand(batch, 2, generator=rng) * 2 - 1,
                "rew": torch.randn(batch, generator=rng),
                "next_obs": torch.randn(batch, 5, generator=rng),
                "done": torch.zeros(batch),
            }
        )
        counts.append(graphs())
    assert not compile_failed()
    assert {"lif_forward", "lif_backward", "encoder_forward", "bias_selu", "bias_selu_backward"} <= set(counts[0])
    assert counts[1] == counts[0] == counts[2], counts
