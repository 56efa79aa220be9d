"""Low-latency acting on the CPU: one agent's forward pass in NumPy on the live weights.

A robot's control loop asks for one action at a time; at batch size one the torch path is
bound by per-operator overhead (about 1 ms for ~60 small operators), NumPy's is a few
times smaller. The arrays are zero-copy views of the CPU parameters, so optimiser steps
show through without any refresh. The function is the same as
:meth:`qcsane.networks.Actor.forward` (``tests/test_policy.py`` holds them equal in float64).
"""

from __future__ import annotations

import numpy as np
import torch

from qcsane.networks import LOG_STD_MAX, LOG_STD_MIN, MLPActor, SpikingActor


def _selu(x: np.ndarray) -> np.ndarray:
    alpha, scale = 1.6732632423543772, 1.0507009873554805
    return scale * np.where(x > 0, x, alpha * np.expm1(np.minimum(x, 0)))


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0)


_ACT = {"selu": _selu, "relu": _relu}


class NumpyPolicy:
    """Member ``member`` of a CPU actor ensemble as NumPy: ``act(obs_norm [B, obs], eps=None)``."""

    def __init__(self, actor, member: int, activation: str) -> None:
        if any(p.device.type != "cpu" for p in actor.parameters()):
            raise ValueError("NumpyPolicy needs CPU parameters")
        view = lambda p: p.detach()[member].numpy()  # noqa: E731 - zero-copy
        self.act_fn = _ACT[activation]
        limit = actor.act_limit
        self.act_limit = limit.numpy() if isinstance(limit, torch.Tensor) else float(limit)
        self.spiking = isinstance(actor, SpikingActor)
        if self.spiking:
            self.mean, self.std = view(actor.encoder_mean), view(actor.encoder_std)
            self.layers = [(view(layer.weight), view(layer.bias)) for layer in actor.snn]
            self.dec_w, self.dec_b = view(actor.decoder_weight), view(actor.decoder_bias)
            self.log_std = [(view(layer.weight), view(layer.bias)) for layer in actor.log_std_net.layers]
            self.spike_ts, self.neurons = actor.spike_ts, actor.neurons
        else:
            assert isinstance(actor, MLPActor)
            self.trunk = [(view(layer.weight), view(layer.bias)) for layer in actor.trunk.layers]
            self.mu_head = (view(actor.mu_head.weight), view(actor.mu_head.bias))
            self.log_std_head = (view(actor.log_std_head.weight), view(actor.log_std_head.bias))

    # Activations are kept feature-major ([features, ...] contiguous) so every product is
    # W @ X with both operands contiguous: OpenBLAS is 3-5x slower on X @ W.T at these sizes.
    def _spiking_mu(self, obs: np.ndarray) -> np.ndarray:
        c, T, B = self.neurons, self.spike_ts, obs.shape[0]
        act = np.exp(-(1.0 / 2.0) * (obs[:, :, None] - self.mean) ** 2 / self.std**2).reshape(B, -1)
        act = np.ascontiguousarray(act.T)  # [N, B]
        volt = np.zeros_like(act)
        x = np.empty((act.shape[0], T, B), dtype=act.dtype)
        for t in range(T):
            volt = volt + act
            x[:, t] = volt > c.encoder_threshold
            volt = volt - x[:, t] * c.encoder_threshold
        for w, b in self.layers:
            syn = (w @ x.reshape(x.shape[0], T * B) + b[:, None]).reshape(-1, T, B)
            cur = np.zeros_like(syn[:, 0])
            volt = np.zeros_like(cur)
            spike = np.zeros_like(cur)
            x = np.empty_like(syn)
            for t in range(T):
                cur = cur * c.current_decay + syn[:, t]
                volt = volt * c.voltage_decay * (1.0 - spike) + cur
                spike = (volt > c.threshold).astype(syn.dtype)
                x[:, t] = spike
        rates = x.mean(1).T.reshape(B, *self.dec_w.shape)
        return (rates * self.dec_w).sum(-1) + self.dec_b

    def _mlp(self, layers, x: np.ndarray, final_activation: bool) -> np.ndarray:
        """x [B, in] -> feature-major output [out, B]."""
        h = np.ascontiguousarray(x.T)
        for i, (w, b) in enumerate(layers):
            h = w @ h + b[:, None]
            if i < len(layers) - 1 or final_activation:
                h = self.act_fn(h)
        return h

    def act(self, obs: np.ndarray, eps: np.ndarray | None = None) -> np.ndarray:
        """Deterministic action act_limit tanh(mu) or, with eps, act_limit tanh(mu + std eps)."""
        if self.spiking:
            mu = self._spiking_mu(obs)
            log_std = None if eps is None else self._mlp(self.log_std, obs, False).T
        else:
            h = self._mlp(self.trunk, obs, True)
            mu = (self.mu_head[0] @ h).T + self.mu_head[1]
            log_std = None if eps is None else (self.log_std_head[0] @ h).T + self.log_std_head[1]
        if eps is not None and log_std is not None:
            mu = mu + np.exp(np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)) * eps
        return self.act_limit * np.tanh(mu)
