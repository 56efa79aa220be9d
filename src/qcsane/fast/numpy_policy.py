"""Low-latency acting on the CPU: one agent's deterministic or sampled action in NumPy.

A robot's control loop asks for one action at a time; at batch size one the torch path is
bound by per-operator overhead (about 1 ms for ~60 small operators), NumPy's is a few
times smaller. The actor hands over zero-copy views of its CPU parameters
(:meth:`qcsane.nn.actors.Actor.numpy_policy`), so optimiser steps show through without
a refresh. The neurons are :mod:`qcsane.neurons`' definitions; ``tests/test_policy.py``
holds this path equal to the torch actor in float64.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from qcsane.functional import LOG_STD_MAX, LOG_STD_MIN, NUMPY_ACTIVATIONS
from qcsane.neurons import Neuron, encoder_step, population_decode, receptive_fields

Layer = tuple[np.ndarray, np.ndarray]  # weight [out, in], bias [out]


@dataclass
class SpikingArrays:
    """One PopSAN agent's parameters as arrays (stacked member dimension removed)."""

    encoder_mean: np.ndarray  # [obs_dim, pop]
    encoder_std: np.ndarray
    snn: Sequence[Layer]
    decoder_weight: np.ndarray  # [act_dim, pop]
    decoder_bias: np.ndarray
    log_std: Sequence[Layer]
    spike_ts: int
    neurons: Neuron


@dataclass
class MLPArrays:
    """One SAC MLP agent's parameters as arrays."""

    trunk: Sequence[Layer]
    mu_head: Layer
    log_std_head: Layer


class NumpyPolicy:
    """One agent as NumPy: ``act(obs_norm [B, obs], eps=None)``."""

    def __init__(self, params: SpikingArrays | MLPArrays, activation: str, act_limit: float | np.ndarray) -> None:
        self.params, self.act_fn, self.act_limit = params, NUMPY_ACTIVATIONS[activation], act_limit

    # Activations are kept feature-major ([features, ...] contiguous) so every product is
    # W @ X with both operands contiguous: OpenBLAS is 3-5x slower on X @ W.T at these sizes.
    def spike_trains(self, obs: np.ndarray) -> list[np.ndarray]:
        """Spikes [neurons, T, B] of every population, encoder first, output population last."""
        p = self.params
        assert isinstance(p, SpikingArrays), "spike trains exist for the spiking actor only"
        c, T, B = p.neurons, p.spike_ts, obs.shape[0]
        act = np.ascontiguousarray(receptive_fields(obs, p.encoder_mean, p.encoder_std).T)  # [N, B]
        volt = np.zeros_like(act)
        x = np.empty((act.shape[0], T, B), dtype=act.dtype)
        for t in range(T):
            volt, x[:, t] = encoder_step(volt, act, c)
        trains = [x]
        for w, b in p.snn:
            syn = (w @ x.reshape(x.shape[0], T * B) + b[:, None]).reshape(-1, T, B)
            state = c.initial(syn[:, 0])
            x = np.empty_like(syn)
            for t in range(T):
                state, x[:, t] = c.step(state, syn[:, t])
            trains.append(x)
        return trains

    def _spiking_mu(self, p: SpikingArrays, obs: np.ndarray) -> np.ndarray:
        return self._decoder_mu(p, self.spike_trains(obs)[-1], obs.shape[0])

    @staticmethod
    def _decoder_mu(p: SpikingArrays, output_spikes: np.ndarray, batch: int) -> np.ndarray:
        """The population decoder: each action a weighted sum of its neurons' firing rates, plus bias."""
        rates = output_spikes.mean(1).T.reshape(batch, *p.decoder_weight.shape)
        return population_decode(rates, p.decoder_weight, p.decoder_bias)

    def decode(self, output_spikes: np.ndarray, batch: int) -> np.ndarray:
        """Deterministic actions from the output population's spikes [N_out, T, B] (e.g. another simulator's)."""
        p = self.params
        assert isinstance(p, SpikingArrays)
        return self.act_limit * np.tanh(self._decoder_mu(p, output_spikes, batch))

    def _mlp(self, layers: Sequence[Layer], x: np.ndarray, final_activation: bool) -> np.ndarray:
        """x [B, in] -> feature-major output [out, B]."""
        h = np.ascontiguousarray(x.T)
        for i, (w, b) in enumerate(layers):
            h = w @ h + b[:, None]
            if i < len(layers) - 1 or final_activation:
                h = self.act_fn(h)
        return h

    def act(self, obs: np.ndarray, eps: np.ndarray | None = None) -> np.ndarray:
        """Deterministic action act_limit tanh(mu) or, with eps, act_limit tanh(mu + std eps)."""
        p = self.params
        log_std = None
        if isinstance(p, SpikingArrays):
            mu = self._spiking_mu(p, obs)
            if eps is not None:
                log_std = self._mlp(p.log_std, obs, False).T
        else:
            h = self._mlp(p.trunk, obs, True)
            mu = (p.mu_head[0] @ h).T + p.mu_head[1]
            if eps is not None:
                log_std = (p.log_std_head[0] @ h).T + p.log_std_head[1]
        if eps is not None and log_std is not None:
            mu = mu + np.exp(np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)) * eps
        return self.act_limit * np.tanh(mu)
