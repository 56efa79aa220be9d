"""bf16 mixed precision and the whole-update compile: the same update as fp32 eager, within stated tolerances."""

from __future__ import annotations

import pytest
import torch

from qcsane import QCSANE, Config, Runtime
from qcsane.errors import ConfigError

SMALL = dict(hidden_sizes=(64, 64), batch_size=64, replay_size=128, seed=6)


def parameter_change_error(walker_spec, batch, precision: str, backend: str = "stacked") -> float:
    """One update from identical state in fp32 and in ``precision``: |dtheta_p - dtheta_32| / |dtheta_32|."""
    runs = {}
    for p in ("fp32", precision):
        model = QCSANE(walker_spec, Config(**SMALL), Runtime("cpu", backend if p == precision else "stacked", p))
        before = [t.detach().clone() for t in (*model.actor_params, *model.critic_params)]
        torch.manual_seed(0)
        model.update(batch(walker_spec, 64), model.draw_noise(64))
        after = [t.detach() for t in (*model.actor_params, *model.critic_params)]
        runs[p] = torch.cat([(a - b).flatten() for a, b in zip(after, before)])
    return float((runs[precision] - runs["fp32"]).norm() / runs["fp32"].norm())


def test_bf16_update_is_close_to_fp32(walker_spec, batch) -> None:
    """bf16 rounds the products' operands (weights, activations; spikes are exact): a small relative change.

    Adam's first step is lr * sign(g) almost everywhere, so the change differs only where rounding flips a
    gradient's sign or a spike: measured 0.02-0.1 here; a bf16 path that skipped a term would give about 1.
    """
    error = parameter_change_error(walker_spec, batch, "bf16")
    assert 0.0 < error < 0.3, error


def test_bf16_forward_is_close_and_spikes_mostly_agree(walker_spec) -> None:
    fp32 = QCSANE(walker_spec, Config(**SMALL), Runtime("cpu", "stacked", "fp32"))
    bf16 = QCSANE(walker_spec, Config(**SMALL), Runtime("cpu", "stacked", "bf16"))
    obs = torch.randn(3, 128, walker_spec.obs_dim).clamp(-3, 3)
    with torch.no_grad():
        a32, _ = fp32.actor(obs, deterministic=True, with_logprob=False)
        a16, _ = bf16.actor(obs, deterministic=True, with_logprob=False)
        q32, q16 = fp32.critic(obs[0], a32[0]), bf16.critic(obs[0], a32[0])
    assert a16.dtype == torch.float32 and q16.dtype == torch.float32
    diff = (a16 - a32).abs()
    # most actions see no spike flip at all; a flip in the output population moves one action by ~0.1
    assert float((diff < 1e-6).float().mean()) > 0.8 and float(diff.mean()) < 0.01, (diff > 1e-6).float().mean()
    torch.testing.assert_close(q16, q32, rtol=0.02, atol=0.02)


def test_tf32_needs_cuda() -> None:
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ConfigError, match="tf32 needs a CUDA device"):
        Runtime("cpu", precision="tf32").torch_device()


@pytest.mark.slow
@pytest.mark.parametrize("alpha_auto", [False, True])
def test_whole_update_compile_computes_the_same_update(walker_spec, batch, alpha_auto) -> None:
    """compiled-update runs the stacked code under torch.compile: the same update (float64), every agent selected.

    Compiled once: after the first update, neither the next calls nor selecting another agent
    (data, not a constant of the graph) compile a new graph (dynamo's count of unique graphs).
    """
    from torch._dynamo.utils import counters

    config = Config(hidden_sizes=(32, 32), batch_size=16, replay_size=64, seed=8, alpha_auto=alpha_auto)
    plain = QCSANE(walker_spec, config, Runtime("cpu", "stacked")).to(torch.float64)
    whole = QCSANE(walker_spec, config, Runtime("cpu", "compiled-update")).to(torch.float64)
    graphs = []
    for step in range(5):
        plain.selected = whole.selected = step % 3
        data, noise = batch(walker_spec, 16, seed=step), plain.draw_noise(16)
        a, b = plain.update(data, noise), whole.update(data, noise)
        torch.testing.assert_close(a["loss_q"], b["loss_q"], rtol=1e-9, atol=1e-12)
        graphs.append(counters["stats"]["unique_graphs"])
    assert graphs[0] > 0 and graphs[1:] == [graphs[0]] * 4, graphs
    for net in ("actor", "critic", "critic_target"):
        for (name, p), q in zip(getattr(plain, net).named_parameters(), getattr(whole, net).parameters()):
            torch.testing.assert_close(p, q, rtol=1e-7, atol=1e-9, msg=f"{net}.{name}")
    assert plain.alpha == pytest.approx(whole.alpha, rel=1e-12) and (plain.alpha != config.alpha) == alpha_auto


@pytest.mark.slow
def test_the_whole_update_compiles_the_spiking_networks_without_a_graph_break(walker_spec, batch) -> None:
    """The networks trace whole: the update's only graph breaks are its backward calls and the optimisers'.

    A break inside the actor (e.g. a ContextVar read, which dynamo cannot trace) splits the update into
    pieces that are slower and round otherwise: since 8b77cc0 every actor pass broke it, 20 breaks per
    update, and a spiking run's training no longer reproduced the commit it came from.
    """
    model = QCSANE(
        walker_spec, Config(hidden_sizes=(16, 16), batch_size=8, replay_size=64), Runtime("cpu", "compiled-update")
    )
    explained = torch._dynamo.explain(model.update_step)(
        model.batch_to_tensors(batch(walker_spec, 8)), model.draw_noise(8)
    )
    inside = [
        f"{frame.filename}:{frame.lineno}"
        for reason in explained.break_reasons
        for frame in reason.user_stack[-1:]
        if "/qcsane/" in frame.filename and not frame.filename.endswith("qcsane/model.py")
    ]
    assert inside == [] and explained.graph_break_count <= 8, (inside, explained.graph_break_count)
