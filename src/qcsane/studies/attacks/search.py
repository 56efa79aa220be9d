"""The attacks' searches in the ball, batched: every candidate of a step in one pass of the network.

Each function here is its one-candidate-per-pass form in :mod:`qcsane.studies.attacks.search_plain`
(the form to read against the attacks' definitions) evaluated wider, not changed: the same
random draws in the same order from each row's generator, the same arithmetic on each
candidate, and the same choice among equal values (the first in the plain form's order wins).
A network's pass costs about the same for 20 rows as for 1 on a CPU (overhead, not
arithmetic), so PGD's restarts, SPSA's probes and random search's vertices each go through
the network together. ``QCSANE_ATTACK_SEARCH=plain`` runs the plain forms
(:func:`qcsane.studies.attacks.methods.perturb`); tests/test_attacks.py holds the two equal.

An objective takes k copies of the batch of B states stacked copy-major ([k * B, obs]: rows
r * B .. r * B + B - 1 are copy r) and returns [k * B].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from qcsane.studies.defaults import STEP_FACTOR

Objective = Callable[[Tensor], Tensor]  # z~ [k * B, obs] (k copies of the batch) -> what the attacker maximises
Gradient = Callable[[Tensor], Tensor]  # delta [k * B, obs] -> the objective's gradient (or its estimate) there


class RowNoise:
    """Random draws for a batch of states, row i from generator i: a batch of episodes attacked together
    draws for each episode what it would draw attacked alone (one generator per row)."""

    def __init__(self, gens: Sequence[torch.Generator]) -> None:
        self.gens = list(gens)

    def uniform(self, z: Tensor) -> Tensor:
        """Uniform in [-1, 1), one row per generator, shaped like a row of z [B, obs]."""
        rows = [torch.rand(z.shape[1:], generator=g, dtype=z.dtype) for g in self.gens]
        return torch.stack(rows) * 2 - 1

    def signs(self, z: Tensor) -> Tensor:
        """Rademacher +-1, one row per generator."""
        rows = [torch.randint(0, 2, z.shape[1:], generator=g, dtype=torch.int64) for g in self.gens]
        return torch.stack(rows).to(z.dtype) * 2 - 1

    def permutations(self, n: int) -> Tensor:
        """One random order of 0..n-1 per row, [B, n]."""
        return torch.stack([torch.randperm(n, generator=g) for g in self.gens])


def tile(z: Tensor, rows: int) -> Tensor:
    """z [B, obs] stacked rows // B times, copy-major."""
    return z.repeat(rows // len(z), 1)


def project(delta: Tensor, eps: float) -> Tensor:
    return delta.clamp(-eps, eps)


TIE_ULPS = 16
"""Values closer than this many units in the last place (of the larger magnitude, at least 1) are a tie."""


def keep_better(best: Tensor, best_value: Tensor, delta: Tensor, value: Tensor) -> None:
    """Where value beats best_value by more than rounding, take delta and value (in place); a tie keeps the
    earlier. A spiking actor is piecewise constant, so candidates often tie exactly, and a pass over more
    rows rounds differently in the last bits: without the margin, which of two tied candidates is kept
    would depend on how many rows shared the pass."""
    scale = torch.maximum(value.abs(), best_value.nan_to_num(neginf=0.0).abs()).clamp_min(1.0)  # -inf: no best yet
    better = value - best_value > TIE_ULPS * torch.finfo(value.dtype).eps * scale
    best[better], best_value[better] = delta[better], value[better]


def autograd(objective: Objective, z: Tensor) -> Gradient:
    def grad(delta: Tensor) -> Tensor:
        d = delta.detach().requires_grad_(True)
        with torch.enable_grad():
            (g,) = torch.autograd.grad(objective(tile(z, len(d)) + d).sum(), d)
        return g

    return grad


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
    """Projected signed ascent from ``restarts`` random points of the ball, all restarts at once; the best
    iterate per row over all of them, delta = 0 included (:func:`qcsane.studies.attacks.search_plain.pgd`).

    ``stats["zero_gradient"]`` counts the rows whose every gradient was exactly zero: the attack had
    no signal there (a spiking net whose perturbations flip no spike), so it is a random point.
    """
    size, n = STEP_FACTOR * eps / steps, len(z)
    with torch.no_grad():
        best, best_value = torch.zeros_like(z), objective(z)
    delta = eps * torch.cat([noise.uniform(z) for _ in range(restarts)])  # the plain form's draws, in its order
    wide = tile(z, len(delta))
    run, run_value = torch.zeros_like(delta), torch.full((len(delta),), -torch.inf, dtype=best_value.dtype)
    signal = torch.zeros(len(delta), dtype=torch.bool)
    for _ in range(steps):
        g = grad(delta)
        signal |= (g != 0).any(-1)
        delta = project(delta + size * g.sign(), eps)
        with torch.no_grad():
            keep_better(run, run_value, delta, objective(wide + delta))
    for r in range(restarts):  # each restart's first best, taken in the plain form's order
        rows = slice(r * n, (r + 1) * n)
        keep_better(best, best_value, run[rows], run_value[rows])
    if stats is not None:
        stats["zero_gradient"] = stats.get("zero_gradient", 0.0) + float((~signal.view(restarts, n).any(0)).sum())
    return best


def spsa_grad(objective: Objective, z: Tensor, eps: float, samples: int, noise: RowNoise) -> Gradient:
    """SPSA's estimate of the objective's gradient at delta [B, obs]: ``samples`` pairs of Rademacher probes of
    size eps / 4, all 2 * samples points in one pass (:func:`qcsane.studies.attacks.search_plain.spsa_grad`)."""
    c = eps / 4

    def grad(delta: Tensor) -> Tensor:
        probes = torch.stack([noise.signs(delta) for _ in range(samples)])  # [samples, B, obs]
        with torch.no_grad():
            moved = z + delta
            points = torch.cat([moved + c * probes, moved - c * probes]).reshape(-1, z.shape[1])
            values = objective(points).view(2, samples, len(z))
            est = torch.zeros_like(delta)
            for k in range(samples):  # summed in the plain form's order
                est += ((values[0, k] - values[1, k]) / (2 * c))[:, None] * probes[k]
        return est / samples

    return grad


def random_search(objective: Objective, z: Tensor, eps: float, samples: int, noise: RowNoise) -> Tensor:
    """The best of ``samples`` candidates without a gradient: first random vertices eps * sign(u) of the ball
    (all in one pass), then, from the best so far, one coordinate at a time flipped (kept where it raises
    the objective; each flip depends on the last) (:func:`qcsane.studies.attacks.search_plain.random_search`)."""
    n = len(z)
    with torch.no_grad():
        best, best_value = torch.zeros_like(z), objective(z)
        half, order = (samples + 1) // 2, noise.permutations(z.shape[1])  # each row its own order
        vertices = eps * torch.cat([noise.uniform(z).sign() for _ in range(half)])
        values = objective(tile(z, len(vertices)) + vertices)
        for k in range(half):
            rows = slice(k * n, (k + 1) * n)
            keep_better(best, best_value, vertices[rows], values[rows])
        flip_coordinates(objective, z, eps, best, best_value, order, range(half, samples))
    return best


def flip_coordinates(
    objective: Objective, z: Tensor, eps: float, best: Tensor, best_value: Tensor, order: Tensor, ks: range
) -> None:
    """Random search's second phase, in place: candidate k flips coordinate order[(k - half) % obs] of the best."""
    rows, half = torch.arange(len(z)), ks.start
    for k in ks:
        delta = best.clone()
        dim = order[:, (k - half) % z.shape[1]]
        delta[rows, dim] = torch.where(delta[rows, dim] == 0, eps, -delta[rows, dim])
        keep_better(best, best_value, delta, objective(z + delta))
