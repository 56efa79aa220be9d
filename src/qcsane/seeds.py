"""Named seed streams: every random choice of a run derives its seed from (run seed, stream, keys).

Streams are independent of each other (numpy's SeedSequence), so e.g. adding test
episodes never shifts the training episodes' resets.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class SeedStream(IntEnum):
    """What a derived seed is for (the values are part of the reproducibility contract: never renumber)."""

    TRAIN_EPISODE = 0
    """Reset of training episode k: keys (k,)."""
    TEST_EPISODE = 1
    """Reset of the end-of-epoch test episode j of epoch e: keys (e, j)."""
    EVALUATE = 2
    """Reset of episode j of ``qcsane evaluate``: keys (j,)."""
    ROBUSTNESS_RESET = 3
    """Reset of episode e of a robustness cell: keys (e,)."""
    ROBUSTNESS_NOISE = 4
    """Sensor-noise generator of a robustness episode: keys (e, dim + 1, sigma in micro-units)."""
    HELDOUT_EPISODE = 5
    """Reset of the end-of-epoch held-out episode j of epoch e (the selected agent, after selection): keys (e, j)."""
    DIAGNOSTICS = 6
    """Replay states the end-of-epoch diagnostics of epoch e are computed on: keys (e,)."""
    ATTACK = 7
    """The attacker's generator in episode j of an attack cell: keys (j, method index, eps in micro-units)."""
    SARSA_EPISODE = 8
    """Reset of episode j of robust Sarsa's training data: keys (j,)."""
    ACTION_NOISE = 9
    """Action-noise generator of episode j of a shift cell: keys (j, std in micro-units)."""


def derive_seed(run_seed: int, stream: SeedStream, *keys: int) -> int:
    """A 32-bit seed derived from the run seed, the stream and integer keys."""
    return int(np.random.SeedSequence([int(run_seed), int(stream), *(int(k) for k in keys)]).generate_state(1)[0])


def test_seeds(run_seed: int, epoch: int, num_episodes: int) -> list[int]:
    """The reset seeds of epoch ``epoch``'s test, on which every agent plays and the winner is selected."""
    return [derive_seed(run_seed, SeedStream.TEST_EPISODE, epoch, j) for j in range(num_episodes)]


def heldout_seeds(run_seed: int, epoch: int, num_episodes: int) -> list[int]:
    """Reset seeds for the selected agent after epoch ``epoch``'s selection, disjoint from its test seeds.

    From their own stream; one that happens to equal a test seed of the epoch is skipped, so
    the two sets are disjoint by construction.
    """
    selection = set(test_seeds(run_seed, epoch, num_episodes))
    seeds: list[int] = []
    key = 0
    while len(seeds) < num_episodes:
        seed = derive_seed(run_seed, SeedStream.HELDOUT_EPISODE, epoch, key)
        key += 1
        if seed not in selection and seed not in seeds:
            seeds.append(seed)
    return seeds
