"""Helpers the tests share that the library itself never needs."""

from __future__ import annotations

import torch
from torch import Tensor

from qcsane.fast import kernels
from qcsane.fast.spiking import encoder_forward
from qcsane.nn.actors import SpikingActor
from qcsane.nn.stacked import Member, Stacked, pick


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
