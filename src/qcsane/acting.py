"""How a model acts, as one object: Stable-Baselines3's ``predict`` on raw observations, the torch forward that
defines an action, and the one fast path, all of one actor.

:class:`Acting` is built with its model (``Model.policy``): ``policy.forward`` is the definition (any
agent, torch); ``policy(obs, deterministic)`` is the fast path of the selected agent, one observation at
a time (training, ``predict``), which is the function of the forward: where the runtime asks for NumPy
acting it runs in NumPy, on zero-copy views of the live weights on a CPU, or on a CPU copy refreshed
lazily after each round of updates elsewhere (one copy per round instead of a launch-bound forward per
step). The exploration noise is drawn from torch's generator either way, as the forward draws it.
``Model.act``, ``act_all``, ``act_fast`` and ``predict`` are one-line calls of it.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch

from qcsane.errors import ModelError


class Acting:
    """The acting surface of ``model``; ``numpy``: the fast path runs in NumPy (the runtime's acting)."""

    def __init__(self, model: Any, numpy: bool = False) -> None:  # a Model: it holds its policy, not the reverse
        self.model, self.numpy = model, numpy
        self.reset()

    # ------------------------------------------------------------------ the definition
    @torch.no_grad()
    def forward(self, obs: np.ndarray, deterministic: bool, agent: int | None = None) -> np.ndarray:
        """Actions [B, act] of one agent (default: the selected) for normalised obs [B, obs], in the policy's space."""
        m = self.model
        x = torch.as_tensor(obs, device=m.device, dtype=m.dtype).unsqueeze(0)
        idx = m.selected if agent is None else agent
        action, _ = m.actor(x, deterministic=deterministic, with_logprob=False, member=idx)
        return action[0].cpu().numpy()

    @torch.no_grad()
    def every(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions [n, B, act] of every agent, agent i on normalised obs[i] ([n, B, obs])."""
        m = self.model
        x = torch.as_tensor(obs, device=m.device, dtype=m.dtype)
        action, _ = m.actor(x, deterministic=deterministic, with_logprob=False)
        return action.cpu().numpy()

    # ------------------------------------------------------------------ the fast path
    def __call__(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """The selected agent's actions for normalised obs [B, obs]: the function of :meth:`forward`."""
        if not self.numpy:
            return self.forward(obs, deterministic)
        return self._numpy(obs, deterministic)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        """Stable-Baselines3's signature: raw observation(s) -> (action(s) in the environment's own units, state).

        For an asymmetric action box the policy acts in [-1, 1] (training rescales the env); the
        action returned is mapped back onto the box, as a robot driving the raw env needs.
        """
        spec = self.model.spec
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        if obs.shape[-1] != spec.obs_dim or obs.ndim not in (1, 2):
            raise ModelError(f"observation must have shape ({spec.obs_dim},) or (B, {spec.obs_dim}), got {obs.shape}")
        if not np.all(np.isfinite(obs)):
            raise ModelError("observation contains NaN or inf")
        batch = self.model.normalizer.normalize(obs.reshape(-1, spec.obs_dim))
        action = spec.to_env_units(self(batch, deterministic))
        return (action[0] if single else action), state

    # ------------------------------------------------------------------ the NumPy path's caches
    def reset(self) -> None:
        """Forget the NumPy policies and the CPU copy (the actor's dtype or device changed)."""
        self.policies: dict[int, Any] = {}
        self.mirror: Any = None
        self.stale = False

    def updated(self) -> None:
        """The live weights changed: refresh the CPU copy before the next action."""
        self.stale = self.mirror is not None

    def rebuilt(self) -> None:
        """The actor itself changed (e.g. its neuron model): make the CPU copy and the NumPy policies anew."""
        self.mirror, self.stale = None, False
        self.policies.clear()

    def _actor(self) -> Any:
        m = self.model
        if m.device.type == "cpu":
            return m.actor
        if self.mirror is None:
            self.mirror = copy.deepcopy(m.actor).to("cpu").requires_grad_(False)
            self.stale = False
        return self.mirror

    @torch.no_grad()
    def _numpy(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        m = self.model
        policy = self.policies.get(m.selected)
        if policy is None:
            policy = self.policies[m.selected] = self._actor().numpy_policy(m.selected)
        if self.stale:
            for mine, live in zip(self.mirror.parameters(), m.actor.parameters()):
                mine.copy_(live)
            self.stale = False
        dtype = np.float64 if m.dtype == torch.float64 else np.float32
        x = np.asarray(obs, dtype=dtype)
        eps = None if deterministic else torch.randn(x.shape[0], m.spec.act_dim, dtype=m.dtype).numpy()
        return policy.act(x, eps)
