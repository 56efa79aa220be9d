"""The attacks' searches one candidate per pass of the network: the form to read against the definitions
in :mod:`qcsane.studies.attacks.methods`, the oracle :mod:`qcsane.studies.attacks.search`'s batched forms are tested
against, and their benchmark's baseline (``QCSANE_ATTACK_SEARCH=plain``). Same signatures as there.
"""

from __future__ import annotations

import torch
from torch import Tensor

from qcsane.studies.attacks.search import Gradient, Objective, RowNoise, flip_coordinates, keep_better, project
from qcsane.studies.defaults import STEP_FACTOR


def pgd(
    objective: Objective,
    z: Tensor,
    eps: float,
    steps: int,
    grad: Gradient,
    noise: RowNoise,
    restarts: int = 1,
    stats: dict[str, float] | None = None,
) -> Tensor:
    """Projected signed ascent from ``restarts`` random points of the ball, one restart after the other (at
    delta = 0 the MAD objective has no gradient); the best iterate per row over all, delta = 0 included."""
    size = STEP_FACTOR * eps / steps
    with torch.no_grad():
        best, best_value = torch.zeros_like(z), objective(z)
    signal = torch.zeros(z.shape[0], dtype=torch.bool)
    for _ in range(restarts):
        delta = eps * noise.uniform(z)
        for _ in range(steps):
            g = grad(delta)
            signal |= (g != 0).any(-1)
            delta = project(delta + size * g.sign(), eps)
            with torch.no_grad():
                keep_better(best, best_value, delta, objective(z + delta))
    if stats is not None:
        stats["zero_gradient"] = stats.get("zero_gradient", 0.0) + float((~signal).sum())
    return best


def spsa_grad(objective: Objective, z: Tensor, eps: float, samples: int, noise: RowNoise) -> Gradient:
    """SPSA's estimate of the objective's gradient at delta: Rademacher probes of size eps / 4, a pair at a time."""
    c = eps / 4

    def grad(delta: Tensor) -> Tensor:
        est = torch.zeros_like(delta)
        with torch.no_grad():
            for _ in range(samples):
                probe = noise.signs(delta)
                up, down = objective(z + delta + c * probe), objective(z + delta - c * probe)
                est += ((up - down) / (2 * c))[:, None] * probe
        return est / samples

    return grad


def random_search(objective: Objective, z: Tensor, eps: float, samples: int, noise: RowNoise) -> Tensor:
    """The best of ``samples`` candidates without a gradient: first random vertices eps * sign(u) of the ball,
    then, from the best so far, one coordinate at a time flipped (kept where it raises the objective)."""
    with torch.no_grad():
        best, best_value = torch.zeros_like(z), objective(z)
        half, order = (samples + 1) // 2, noise.permutations(z.shape[1])  # each row its own order
        for _ in range(half):
            delta = eps * noise.uniform(z).sign()
            keep_better(best, best_value, delta, objective(z + delta))
        flip_coordinates(objective, z, eps, best, best_value, order, range(half, samples))
    return best
