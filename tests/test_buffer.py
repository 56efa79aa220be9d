"""Replay buffer and the running observation normaliser."""

from __future__ import annotations

import numpy as np
import pytest

from qcsane.buffer import ReplayBuffer, RunningNormalizer


def test_normaliser_statistics_equal_numpy_of_what_was_stored() -> None:
    rng = np.random.default_rng(0)
    data = rng.normal(3.0, 2.5, size=(500, 4)) * np.array([1.0, 10.0, 0.1, 1.0])
    norm = RunningNormalizer(4, update_every=50)
    for row in data:
        norm.observe(row)
    np.testing.assert_allclose(norm.mean, data.mean(0), rtol=1e-7)
    np.testing.assert_allclose(norm.var, data.var(0), rtol=1e-6)
    # an incomplete block is not counted until it is full
    for row in data[:10]:
        norm.observe(row)
    np.testing.assert_allclose(norm.mean, data.mean(0), rtol=1e-7)


def test_normalize_clips_and_scales() -> None:
    norm = RunningNormalizer(2, update_every=2, clip=3.0)
    norm.observe(np.array([0.0, 0.0]))
    norm.observe(np.array([2.0, 4.0]))  # mean (1, 2), var (1, 4)
    out = norm.normalize(np.array([[2.0, 100.0]]))
    np.testing.assert_allclose(out, [[1.0, 3.0]], rtol=1e-6)
    assert out.dtype == np.float32


def test_buffer_ring_samples_and_round_trip(tmp_path) -> None:
    buf = ReplayBuffer(3, 2, capacity=5, normalizer=RunningNormalizer(3, update_every=2))
    for i in range(7):
        buf.store(np.full(3, i), np.full(2, i), float(i), np.full(3, i + 1), i == 6)
    assert len(buf) == 5 and buf.ptr == 2
    assert sorted(buf.rew.tolist()) == [2.0, 3.0, 4.0, 5.0, 6.0]
    batch = buf.sample(64, np.random.default_rng(0))
    assert batch["obs"].shape == (64, 3) and np.all(np.abs(batch["obs"]) <= 3)
    np.testing.assert_allclose(batch["obs"], buf.normalizer.normalize(batch["obs"] * 0 + batch["rew"][:, None]))
    with open(tmp_path / "b.npz", "wb") as fh:
        buf.save(fh)
    other = ReplayBuffer(3, 2, capacity=5, normalizer=RunningNormalizer(3))  # the statistics are the model's
    other.load(tmp_path / "b.npz")
    for k in ReplayBuffer.FIELDS:
        np.testing.assert_array_equal(getattr(other, k), getattr(buf, k))
    assert other.ptr == buf.ptr
    with pytest.raises(ValueError, match="does not match"):
        ReplayBuffer(3, 2, capacity=6, normalizer=RunningNormalizer(3)).load(tmp_path / "b.npz")


def test_sampling_an_empty_buffer_is_refused() -> None:
    with pytest.raises(RuntimeError, match="empty"):
        ReplayBuffer(1, 1, 4, RunningNormalizer(1)).sample(2, np.random.default_rng(0))
