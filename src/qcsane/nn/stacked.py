"""Ensembles of networks stored as stacked weights: one batched product per layer.

Every module here holds ``members`` independent networks (the n agents, or the m
critics) as parameters with a leading member dimension, so an ensemble is evaluated in
one ``baddbmm`` per layer instead of one module call per member. Adam is elementwise, so
optimising the stacked parameters is the same as optimising each member on its own.

Each ensemble also names its parameters in the per-member layout of the published code
(:meth:`Stacked.layout`): that one mapping serves the golden-vector tests, the
reference implementation and export.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import torch
from torch import Tensor, nn

from qcsane.fast.dense import dense_layer
from qcsane.fast.mode import Executes

Layout = dict[str, tuple[Tensor, tuple[int, ...]]]
"""Published parameter name -> (stacked tensor, shape of one member in the published layout)."""


Member = int | Tensor | None
"""Which member of an ensemble: all (None), one by number, or one by a LongTensor [1] (data, not a constant:
a compiled update that selects by tensor serves every selected agent with one graph)."""


def pick(param: Tensor, member: Member) -> Tensor:
    """The whole stack, or one member kept as a stack of one (by number: a view, so optimiser steps show through)."""
    if member is None:
        return param
    if isinstance(member, Tensor):
        return param.index_select(0, member)
    return param[member : member + 1]


class Stacked(nn.Module):
    """An ensemble whose members can be read and written in the published per-member layout."""

    members: int

    def layout(self) -> Layout:
        raise NotImplementedError

    def member_state(self, member: int) -> dict[str, Tensor]:
        """One member's parameters in the published layout (detached copies)."""
        return {name: t.detach()[member].reshape(shape).clone() for name, (t, shape) in self.layout().items()}

    @torch.no_grad()
    def load_member_state(self, member: int, params: dict[str, Tensor]) -> None:
        """Copy one member's parameters, given in the published layout, into member ``member``."""
        names = self.layout()
        missing = sorted(set(names) - set(params))
        if missing:
            raise KeyError(f"missing parameters: {', '.join(missing)}")
        for name, (stacked, shape) in names.items():
            value = torch.as_tensor(params[name])
            if tuple(value.shape) != shape:
                raise ValueError(f"parameter {name} has shape {tuple(value.shape)}, expected {shape}")
            stacked[member].copy_(value.reshape(stacked.shape[1:]))


class StackedLinear(nn.Module, Executes):
    """``members`` independent affine maps, weight [members, out, in] (nn.Linear layout per member).

    Its ``mode`` says how its products execute (set from above: :func:`qcsane.accelerate.execution`).
    """

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        # nn.Linear's default initialisation, U(-1/sqrt(in), 1/sqrt(in)), for each member.
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(members, out_features, in_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, out_features).uniform_(-bound, bound))

    def forward(self, x: Tensor, member: Member = None) -> Tensor:
        """x [members, M, in] -> [members, M, out]; with ``member``, that member alone (x [1, M, in])."""
        return self.mode.active().affine(x, pick(self.weight, member), pick(self.bias, member))

    def layout(self, prefix: str) -> Layout:
        return {
            f"{prefix}.weight": (self.weight, tuple(self.weight.shape[1:])),
            f"{prefix}.bias": (self.bias, tuple(self.bias.shape[1:])),
        }


class StackedMLP(nn.Module, Executes):
    """An ensemble of MLPs; hidden layers use ``activation``, the output is linear.

    ``mode`` says how it executes (:class:`~qcsane.fast.mode.Mode`, set from above): e.g. each
    hidden layer's bias and activation fused by torch.compile; the function is the same.
    """

    def __init__(self, members: int, sizes: Sequence[int], activation: str, final_activation: bool = False) -> None:
        super().__init__()
        self.layers = nn.ModuleList(StackedLinear(members, i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        self.activation = activation
        self.final_activation = final_activation

    @property
    def linear_layers(self) -> list[StackedLinear]:
        return [cast(StackedLinear, layer) for layer in self.layers]

    def layout(self, prefix: str) -> Layout:
        """``{prefix}.layer{i}.weight`` / ``.bias`` for every layer."""
        out: Layout = {}
        for i, layer in enumerate(self.linear_layers):
            out.update(layer.layout(f"{prefix}.layer{i}"))
        return out

    def forward(self, x: Tensor, member: Member = None, frozen: bool = False) -> Tensor:
        """``frozen``: treat the weights as constants (gradients flow to x only)."""
        mode = self.mode.active()
        last = len(self.layers) - 1
        for i, layer in enumerate(self.linear_layers):
            weight, bias = pick(layer.weight, member), pick(layer.bias, member)
            if frozen:
                weight, bias = weight.detach(), bias.detach()
            if i < last or self.final_activation:
                x = dense_layer(x, weight, bias, self.activation, mode)
            else:
                x = mode.affine(x, weight, bias)
        return x
