"""The m critics: Q_j(s, a) -> c heads (one per quantile level), evaluated as one stacked MLP."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from qcsane.nn.stacked import Layout, Stacked, StackedMLP


class CriticEnsemble(Stacked):
    """m critics with c heads each; per member the layout ``layer{k}.weight`` / ``.bias``."""

    def __init__(
        self,
        members: int,
        obs_dim: int,
        act_dim: int,
        hidden_sizes: Sequence[int],
        n_heads: int,
        activation: str,
    ) -> None:
        super().__init__()
        self.members = members
        self.net = StackedMLP(members, [obs_dim + act_dim, *hidden_sizes, n_heads], activation)

    def layout(self) -> Layout:
        return {name.removeprefix("q."): v for name, v in self.net.layout("q").items()}

    def forward(self, obs: Tensor, act: Tensor, frozen: bool = False) -> Tensor:
        """obs [M, obs_dim], act [M, act_dim] -> heads [members, M, c].

        ``frozen`` evaluates the critics as constants, for the actors' loss: the backward then
        computes no critic weight gradients at all.
        """
        x = torch.cat([obs, act], dim=-1)
        return self.net(x.expand(self.members, *x.shape), frozen=frozen)
