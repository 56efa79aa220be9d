"""Helpers the tests share that the library itself never needs."""

from __future__ import annotations

import torch
from torch import Tensor

from qcsane import Model
from qcsane.fast import kernels
from qcsane.fast.spiking import encoder_forward
from qcsane.nn.actors import SpikingActor
from qcsane.nn.stacked import Member, Stacked, pick
from qcsane.reference import ReferenceQCSANE


def member_grad(net: Stacked, member: int, name: str) -> Tensor:
    """Gradient of one member's parameter, reshaped to the published layout."""
    stacked, shape = net.layout()[name]
    assert stacked.grad is not None, f"no gradient for {name}"
    return stacked.grad[member].reshape(shape)


@torch.no_grad()
def encoder_spikes(actor: SpikingActor, obs: Tensor, member: Member = None) -> Tensor:
    """Encoder spike trains [members, T, B, obs_dim * pop] of a PopSAN actor."""
    mean, std = pick(actor.encoder_mean, member), pick(actor.encoder_std, member)
    return encoder_forward(False, obs, mean, std, actor.spike_ts, actor.neurons)


def compile_failed() -> bool:
    """Whether torch.compile has failed for any kernel in this process (those run eagerly)."""
    return any(k.failed for k in kernels.KERNELS)


def assert_same_weights(model: Model, ref: ReferenceQCSANE) -> None:
    for i, agent in enumerate(ref.agents):
        for name, value in model.actor.member_state(i).items():
            torch.testing.assert_close(agent.state_dict()[name], value, rtol=1e-7, atol=1e-9, msg=f"agent {i} {name}")
    for stack, nets in ((model.critic, ref.critics), (model.critic_target, ref.targets)):
        for j, q in enumerate(nets):
            for name, value in stack.member_state(j).items():
                torch.testing.assert_close(q.net.state_dict()[name], value, rtol=1e-7, atol=1e-9, msg=f"{j} {name}")


def train_both(model: Model, ref: ReferenceQCSANE, batch, steps: int = 4) -> None:
    """The same batches and noise through both updates; losses and weights must agree."""
    for step in range(steps):
        data = batch(model.spec, 24, seed=step)
        noise = model.draw_noise(24)
        stats = model.update(data, noise)
        ref_stats = ref.update(model.batch_to_tensors(data), noise)
        torch.testing.assert_close(stats["loss_q"], ref_stats["loss_q"], rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(stats["loss_pi"], ref_stats["loss_pi"], rtol=1e-9, atol=1e-12)
    assert_same_weights(model, ref)
