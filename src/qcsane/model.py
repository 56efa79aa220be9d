"""The QC_SANE model: the ensemble of agents, the critics, one update step, acting, selection, save/load.

:class:`Model` knows the environment only through its spaces (:class:`~qcsane.envs.SpaceSpec`);
the training loop drives it from above (:mod:`qcsane.train`, and :class:`qcsane.QCSANE`,
which adds ``learn``).
"""

from __future__ import annotations

import copy
import io
import logging
import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from torch import Tensor

from qcsane import losses
from qcsane.buffer import RunningNormalizer
from qcsane.config import Config
from qcsane.envs import EnvLike, SpaceSpec, spec_of
from qcsane.errors import ModelError
from qcsane.fast.mode import Mode
from qcsane.files import atomic_write_bytes
from qcsane.nn.actors import Actor, MLPActor, SpikingActor
from qcsane.nn.critics import CriticEnsemble
from qcsane.runtime import Runtime

MODEL_FORMAT = 1
M = TypeVar("M", bound="Model")


def whole_update(step: Callable[..., dict[str, Tensor]], cuda_graphs: bool = False) -> Callable[..., dict[str, Tensor]]:
    """``step`` under torch.compile as a whole (critics, agents, optimisers, Polyak: one program).

    Compiled on the first call (30-60 s on a CPU) and once more for each agent that becomes
    the selected one (its target pass differs); where compilation fails, the first failure
    is reported once as a warning and ``step`` runs eagerly from then on. ``cuda_graphs``:
    torch.compile's mode "reduce-overhead", which replays the compiled update as CUDA graphs.
    """
    # Adam's step carries profiler annotations that dynamo ignores (harmlessly) and says so once per run
    logging.getLogger("torch._dynamo.variables.ctx_manager").setLevel(logging.ERROR)
    compiled = torch.compile(step, mode="reduce-overhead" if cuda_graphs else None)
    failed = False

    def run(b: dict[str, Tensor], noise: dict[str, Tensor]) -> dict[str, Tensor]:
        nonlocal failed
        if failed:
            return step(b, noise)
        try:
            return compiled(b, noise)
        except Exception as exc:  # noqa: BLE001 - any compiler failure; a real bug re-raises eagerly below
            warnings.warn(f"torch.compile of the whole update failed, running it eagerly: {exc!r:.300}", stacklevel=2)
            failed = True
            return step(b, noise)

    return run


def build_actor(config: Config, spec: SpaceSpec, mode: Mode) -> Actor:
    """The actor ensemble the config asks for."""
    act_limit = spec.act_limit
    limit: Any = float(act_limit[0]) if np.all(act_limit == act_limit[0]) else torch.as_tensor(act_limit)
    if config.actor == "spiking":
        return SpikingActor(
            config.n_agents,
            spec.obs_dim,
            spec.act_dim,
            limit,
            config.encoder_pop_dim,
            config.decoder_pop_dim,
            config.hidden_sizes,
            config.spike_ts,
            config.mean_range,
            config.encoder_std,
            config.activation,
            mode=mode,
        )
    return MLPActor(config.n_agents, spec.obs_dim, spec.act_dim, limit, config.hidden_sizes, config.activation, mode)


class Model:
    """Soft actor-critic with an ensemble of (spiking) actors and quantile critics: the networks and their update.

    ``runtime`` says where and how the math runs (device, backend, threads); it is not
    part of the model and is not saved with it.
    """

    def __init__(self, spec: SpaceSpec, config: Config | None = None, runtime: Runtime | None = None) -> None:
        self.config = config or Config()
        self.runtime = runtime or Runtime()
        self.spec = spec
        self.env_id = self.spec.env_id
        self.runtime.apply_threads()
        self.device = self.runtime.torch_device()
        self.runtime.apply_precision()
        torch.manual_seed(self.config.seed)
        c, s = self.config, self.spec
        # compiled kernels for the compiled backend; compiled-update traces the eager ones whole
        mode = Mode(compiled=self.runtime.backend == "compiled", bf16=self.runtime.precision == "bf16")
        self.actor = build_actor(c, s, mode).to(self.device)
        critic_args = (c.n_critics, s.obs_dim, s.act_dim, c.hidden_sizes, c.n_heads, c.activation, mode)
        self.critic = CriticEnsemble(*critic_args).to(self.device)
        self.critic_target = CriticEnsemble(*critic_args).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.kappa = torch.tensor(c.quantiles, device=self.device)
        self.normalizer = RunningNormalizer(s.obs_dim, c.norm_update_every, c.obs_clip)
        # SAC's automatic entropy tuning (alpha_auto): log(alpha) is learned; else alpha is the constant c.alpha
        self.log_alpha: Tensor | None = None
        if c.alpha_auto:
            # shape (1,), not a scalar: inside torch.compile the single-tensor Adam silently skips a
            # 0-dim tensor (torch 2.13, CPU); fused Adam as for every other parameter
            self.log_alpha = torch.full((1,), math.log(c.alpha), device=self.device, requires_grad=True)
        self.target_entropy = c.target_entropy_per_dim * s.act_dim
        self.selected = 0
        self._policies: dict[int, Any] = {}
        self._mirror: Actor | None = None  # CPU copy of the actor for acting off a CPU device
        self._mirror_stale = False
        self._build_optimizers()
        self._step = self.update_step
        if self.runtime.backend == "compiled-update":
            self._step = whole_update(self.update_step, cuda_graphs=self.device.type == "cuda")

    def _build_optimizers(self) -> None:
        c = self.config
        # Adam is elementwise, so one optimiser over stacked members equals one per member;
        # the fused kernel updates every tensor in one pass (3x faster than foreach on a CPU).
        self.actor_params: list[Tensor] = [*self.actor.mean_path_parameters(), *self.actor.log_std_parameters()]
        self.actor_opt = torch.optim.Adam(
            [
                {"params": self.actor.mean_path_parameters(), "lr": c.actor_lr},
                {"params": self.actor.log_std_parameters(), "lr": c.log_std_lr},
            ],
            fused=True,
        )
        self.critic_params: list[Tensor] = list(self.critic.parameters())
        self.critic_opt = torch.optim.Adam(self.critic_params, lr=c.critic_lr, fused=True)
        self.target_params: list[Tensor] = list(self.critic_target.parameters())
        self.alpha_opt = None
        if self.log_alpha is not None:
            self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=c.alpha_lr, fused=True)

    @property
    def alpha(self) -> float:
        """The entropy coefficient now: the config's, or the learned one."""
        return self.config.alpha if self.log_alpha is None else float(self.log_alpha.detach().exp())

    def to(self: M, dtype: torch.dtype) -> M:
        """Cast networks (e.g. float64 for exactness tests); optimiser state is reset."""
        for net in (self.actor, self.critic, self.critic_target):
            net.to(dtype)
        self.kappa = torch.tensor(self.config.quantiles, device=self.device, dtype=dtype)  # not float32-rounded
        if self.log_alpha is not None:
            self.log_alpha = self.log_alpha.detach().to(dtype).requires_grad_(True)
        self._build_optimizers()
        self._policies.clear()
        self._mirror = None
        return self

    @property
    def dtype(self) -> torch.dtype:
        return self.critic_params[0].dtype

    # ------------------------------------------------------------------ the update (Algorithm 1)
    def draw_noise(self, batch_size: int) -> dict[str, Tensor]:
        """The Gaussian noise of one update: a' for the target, and every agent's a_i."""
        shape = (batch_size, self.spec.act_dim)
        dev, dt = self.device, self.dtype
        return {
            "next": torch.randn(1, *shape, device=dev, dtype=dt),
            "pi": torch.randn(self.config.n_agents, *shape, device=dev, dtype=dt),
        }

    def batch_to_tensors(self, batch: dict[str, np.ndarray]) -> dict[str, Tensor]:
        return {k: torch.as_tensor(v, device=self.device, dtype=self.dtype) for k, v in batch.items()}

    def update(self, batch: dict[str, Any], noise: dict[str, Tensor] | None = None) -> dict[str, Tensor]:
        """One gradient step of the critics, then of every agent, then Polyak averaging.

        ``batch`` holds normalised obs/next_obs, act, rew, done (numpy or tensors);
        ``noise`` (from :meth:`draw_noise`) makes the step a pure function of its inputs.
        Returns detached scalars; nothing here synchronises with the device. The noise is
        drawn here, outside any compiled region, so every backend uses torch's RNG stream.
        """
        b = self.batch_to_tensors(batch)
        noise = noise if noise is not None else self.draw_noise(b["obs"].shape[0])
        self._mirror_stale = self._mirror is not None
        return self._step(b, noise)

    def update_step(self, b: dict[str, Tensor], noise: dict[str, Tensor]) -> dict[str, Tensor]:
        """The update on tensors: what the ``compiled-update`` backend hands to torch.compile whole."""
        c = self.config
        obs, act, next_obs = b["obs"], b["act"], b["next_obs"]
        # fixed: the paper's constant; learned: this update's value, a constant of the losses below
        alpha: float | Tensor = c.alpha if self.log_alpha is None else self.log_alpha.detach().exp()

        # Critics: y = r + gamma (1 - d) (min_j mean_k Qbar_j^k(s', a') - alpha log pi(a'|s'))
        with torch.no_grad(), self.actor.fixed_shapes():
            next_act, next_logp = self.actor(next_obs.unsqueeze(0), eps=noise["next"], member=self.selected)
            target_heads = self.critic_target(next_obs, next_act[0])
            y = losses.critic_target(
                target_heads, b["rew"], b["done"], next_logp[0], c.gamma, alpha, c.critic_loss, c.drop_per_net
            )
        heads = self.critic(obs, act)
        loss_q = losses.critic_loss(heads, y, c.critic_loss, self.kappa)
        self.critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        self.critic_opt.step()

        # Agents: every agent's L_pi through the updated critics in one stacked evaluation;
        # the critics enter as constants, so the gradient reaches the actor parameters only.
        n, B = c.n_agents, obs.shape[0]
        pi_act, logp = self.actor(obs, eps=noise["pi"])
        q_pi = self.critic(obs.repeat(n, 1), pi_act.reshape(n * B, -1), frozen=True).view(c.n_critics, n, B, -1)
        values = losses.actor_values(q_pi, c.critic_loss)
        loss_pi = losses.actor_loss(values, logp, alpha)
        self.actor_opt.zero_grad(set_to_none=True)
        torch.autograd.backward(loss_pi, inputs=self.actor_params)
        self.actor_opt.step()
        if self.log_alpha is not None and self.alpha_opt is not None:
            loss_alpha = losses.alpha_loss(self.log_alpha, logp.detach(), self.target_entropy)
            self.alpha_opt.zero_grad(set_to_none=True)
            loss_alpha.backward()
            self.alpha_opt.step()

        with torch.no_grad():
            torch._foreach_lerp_(self.target_params, self.critic_params, c.tau)
        stats = {
            "loss_q": loss_q.detach(),
            "loss_pi": loss_pi.detach() / n,
            "q": heads.detach().mean(),
            "logp": logp.detach().mean(),
        }
        for i, rate in enumerate(getattr(self.actor, "last_firing_rates", [])):
            stats[f"firing_rate_layer{i}"] = rate
        return stats

    def select(self, returns: Any) -> int:
        """Follow the winner: the agent with the highest test return acts from now on."""
        returns = np.asarray(returns, dtype=np.float64)
        if returns.shape != (self.config.n_agents,):
            raise ModelError(f"select needs one return per agent ({self.config.n_agents}), got shape {returns.shape}")
        self.selected = int(np.argmax(returns))
        return self.selected

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def act_normalized(self, obs: np.ndarray, deterministic: bool, member: int | None = None) -> np.ndarray:
        """Actions [B, act] of one agent (default: the selected one) for normalised obs [B, obs]."""
        x = torch.as_tensor(obs, device=self.device, dtype=self.dtype).unsqueeze(0)
        idx = self.selected if member is None else member
        action, _ = self.actor(x, deterministic=deterministic, with_logprob=False, member=idx)
        return action[0].cpu().numpy()

    @torch.no_grad()
    def act_all(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions [n, B, act] of every agent, agent i on normalised obs[i] ([n, B, obs])."""
        x = torch.as_tensor(obs, device=self.device, dtype=self.dtype)
        action, _ = self.actor(x, deterministic=deterministic, with_logprob=False)
        return action.cpu().numpy()

    def act_fast(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """The selected agent's actions for normalised obs [B, obs], for one observation at a time.

        Same function as :meth:`act_normalized` (on a CPU the same noise stream too); used by
        predict and by the training loop. With ``runtime.acting == 'numpy'`` (default) NumPy
        runs the agent: on a CPU on views of the live weights, elsewhere on a CPU copy
        refreshed after each round of updates (one device-to-host copy per round instead of
        a launch-bound batch-one forward per step).
        """
        if self.runtime.acting == "torch":
            return self.act_normalized(obs, deterministic)
        policy = self._policies.get(self.selected)
        if policy is None:
            policy = self._policies[self.selected] = self._acting_actor().numpy_policy(self.selected)
        if self._mirror_stale:
            self._refresh_mirror()
        dtype = np.float64 if self.dtype == torch.float64 else np.float32
        x = np.asarray(obs, dtype=dtype)
        eps = None if deterministic else torch.randn(x.shape[0], self.spec.act_dim, dtype=self.dtype).numpy()
        return policy.act(x, eps)

    def _acting_actor(self) -> Actor:
        """The live actor on a CPU; elsewhere its CPU mirror (made on first use)."""
        if self.device.type == "cpu":
            return self.actor
        if self._mirror is None:
            self._mirror = copy.deepcopy(self.actor).to("cpu").requires_grad_(False)
            self._mirror_stale = False
        return self._mirror

    @torch.no_grad()
    def _refresh_mirror(self) -> None:
        if self._mirror is not None:
            for mine, live in zip(self._mirror.parameters(), self.actor.parameters()):
                mine.copy_(live)
        self._mirror_stale = False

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
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        if obs.shape[-1] != self.spec.obs_dim or obs.ndim not in (1, 2):
            raise ModelError(
                f"observation must have shape ({self.spec.obs_dim},) or (B, {self.spec.obs_dim}), got {obs.shape}"
            )
        if not np.all(np.isfinite(obs)):
            raise ModelError("observation contains NaN or inf")
        batch = self.normalizer.normalize(obs.reshape(-1, self.spec.obs_dim))
        action = self.spec.to_env_units(self.act_fast(batch, deterministic))
        return (action[0] if single else action), state

    # ------------------------------------------------------------------ persistence
    def model_state(self) -> dict[str, Any]:
        """Everything needed to act and to keep training (not the replay buffer)."""
        return {
            "format": MODEL_FORMAT,
            "config": self.config.to_dict(),
            "spec": self.spec.to_dict(),
            "selected": self.selected,
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "normalizer": self.normalizer.state_dict(),
            "log_alpha": None if self.log_alpha is None else self.log_alpha.detach().clone(),
            "alpha_opt": None if self.alpha_opt is None else self.alpha_opt.state_dict(),
        }

    def load_model_state(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.normalizer.load_state_dict(state["normalizer"])
        if self.log_alpha is not None and self.alpha_opt is not None:
            with torch.no_grad():
                self.log_alpha.copy_(state["log_alpha"])
            self.alpha_opt.load_state_dict(state["alpha_opt"])
        self.selected = int(state["selected"])
        self._mirror_stale = self._mirror is not None

    def save(self, path: str | Path) -> Path:
        """Write the model to ``path`` atomically (a crash leaves the previous file intact)."""
        buf = io.BytesIO()
        torch.save(self.model_state(), buf)
        return atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(
        cls: type[M],
        path: str | Path,
        device: str | None = None,
        env: EnvLike | None = None,
        runtime: Runtime | None = None,
    ) -> M:
        """Load a saved model (a file, or a run directory's best model) onto any device and backend.

        With ``env`` (an id, an instance or a factory), refuse one whose spaces differ.
        """
        path = Path(path)
        if path.is_dir():
            if not (path / "model_best.pt").exists():
                raise ModelError(f"{path} has no model_best.pt (is it a run directory that finished an epoch?)")
            path = path / "model_best.pt"
        if not path.exists():
            raise ModelError(f"no model at {path}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=False)
            if state.get("format") != MODEL_FORMAT:
                raise ModelError(f"{path}: unknown model format {state.get('format')!r}")
            config = Config.from_dict(state["config"])
            spec = SpaceSpec.from_dict(state["spec"])
        except ModelError:
            raise
        except Exception as exc:  # truncated, not a torch file, wrong structure
            raise ModelError(f"{path} is not a readable qcsane model: {exc}") from exc
        if env is not None:
            other = spec_of(env)
            if (other.obs_dim, other.act_dim, other.act_high) != (spec.obs_dim, spec.act_dim, spec.act_high):
                raise ModelError(
                    f"model {path} was trained on {spec.env_id} (obs {spec.obs_dim}, act {spec.act_dim}); "
                    f"{other.env_id} has obs {other.obs_dim}, act {other.act_dim}"
                )
        model = cls(spec, config, (runtime or Runtime()).replace(device=device))
        model.load_model_state(state)
        return model
