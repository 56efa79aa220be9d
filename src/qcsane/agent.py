"""QCSANE: the ensemble of agents, the critics, one update step, acting, selection, save/load."""

from __future__ import annotations

import io
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from qcsane import losses
from qcsane.buffer import RunningNormalizer
from qcsane.config import Config
from qcsane.envs import SpaceSpec, check_env_id, make_env, space_spec
from qcsane.networks import Actor, CriticEnsemble, MLPActor, SpikingActor

MODEL_FORMAT = 1


class ModelError(ValueError):
    """A model file is missing, corrupt, or does not fit the environment."""


def resolve_device(name: str) -> torch.device:
    """'auto' -> CUDA when available, else CPU; 'cuda' without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but torch.cuda.is_available() is False")
    return torch.device(name)


def build_actor(config: Config, spec: SpaceSpec) -> Actor:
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
            layerwise=config.fast,
            compiled=fused_kernels(config),
        )
    return MLPActor(
        config.n_agents,
        spec.obs_dim,
        spec.act_dim,
        limit,
        config.hidden_sizes,
        config.activation,
        fused_kernels(config),
    )


def fused_kernels(config: Config) -> bool:
    """Whether the networks use the torch.compile'd kernels."""
    return config.fast and config.compile


class QCSANE:
    """Soft actor-critic with an ensemble of (spiking) actors and quantile critics.

    >>> agent = QCSANE("InvertedPendulum-v5", Config.preset("qc-sane", seed=0))  # doctest: +SKIP
    >>> agent.learn(total_steps=20_000)                                        # doctest: +SKIP
    >>> action, _ = agent.predict(obs, deterministic=True)                      # doctest: +SKIP
    """

    def __init__(self, env: str | gym.Env | SpaceSpec, config: Config | None = None) -> None:
        self.config = config or Config()
        if isinstance(env, SpaceSpec):
            self.spec = env
        elif isinstance(env, str):
            probe = make_env(env)
            self.spec = space_spec(probe, env)
            probe.close()
        else:
            self.spec = space_spec(env)
        self.env_id = self.spec.env_id
        self.device = resolve_device(self.config.device)
        torch.manual_seed(self.config.seed)
        c, s = self.config, self.spec
        self.actor = build_actor(c, s).to(self.device)
        critic_args = (c.n_critics, s.obs_dim, s.act_dim, c.hidden_sizes, c.n_heads, c.activation, fused_kernels(c))
        self.critic = CriticEnsemble(*critic_args).to(self.device)
        self.critic_target = CriticEnsemble(*critic_args).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.kappa = torch.tensor(c.quantiles, device=self.device)
        self.normalizer = RunningNormalizer(s.obs_dim, c.norm_update_every, c.obs_clip)
        self.selected = 0
        self._policies: dict[int, Any] = {}
        self._build_optimizers()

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

    def to(self, dtype: torch.dtype) -> QCSANE:
        """Cast networks (e.g. float64 for exactness tests); optimiser state is reset."""
        for net in (self.actor, self.critic, self.critic_target):
            net.to(dtype)
        self.kappa = self.kappa.to(dtype)
        self._build_optimizers()
        self._policies.clear()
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
        Returns detached scalars; nothing here synchronises with the device.
        """
        c = self.config
        b = self.batch_to_tensors(batch)
        obs, act, next_obs = b["obs"], b["act"], b["next_obs"]
        noise = noise if noise is not None else self.draw_noise(obs.shape[0])

        # Critics: y = r + gamma (1 - d) (min_j mean_k Qbar_j^k(s', a') - alpha log pi(a'|s'))
        with torch.no_grad(), self.actor.compiled_inference():
            next_act, next_logp = self.actor(next_obs.unsqueeze(0), eps=noise["next"], member=self.selected)
            target_heads = self.critic_target(next_obs, next_act[0])
            y = losses.critic_target(
                target_heads, b["rew"], b["done"], next_logp[0], c.gamma, c.alpha, c.critic_loss, c.drop_per_net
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
        loss_pi = losses.actor_loss(values, logp, c.alpha)
        self.actor_opt.zero_grad(set_to_none=True)
        torch.autograd.backward(loss_pi, inputs=self.actor_params)
        self.actor_opt.step()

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
            raise ValueError(f"select needs one return per agent ({self.config.n_agents}), got shape {returns.shape}")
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
        """The selected agent's actions for normalised obs [B, obs]: NumPy on CPU, torch elsewhere.

        Same function as :meth:`act_normalized` (same noise stream too); used by predict and
        by the training loop, where one observation at a time is the case.
        """
        if self.device.type != "cpu":
            return self.act_normalized(obs, deterministic)
        policy = self._policies.get(self.selected)
        if policy is None:
            from qcsane.policy import NumpyPolicy

            policy = self._policies[self.selected] = NumpyPolicy(self.actor, self.selected, self.config.activation)
        dtype = np.float64 if self.dtype == torch.float64 else np.float32
        x = np.asarray(obs, dtype=dtype)
        eps = None if deterministic else torch.randn(x.shape[0], self.spec.act_dim, dtype=self.dtype).numpy()
        return policy.act(x, eps)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, Any]:
        """Stable-Baselines3's signature: raw observation(s) -> (action(s), state)."""
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        if obs.shape[-1] != self.spec.obs_dim or obs.ndim not in (1, 2):
            raise ValueError(
                f"observation must have shape ({self.spec.obs_dim},) or (B, {self.spec.obs_dim}), got {obs.shape}"
            )
        if not np.all(np.isfinite(obs)):
            raise ValueError("observation contains NaN or inf")
        batch = self.normalizer.normalize(obs.reshape(-1, self.spec.obs_dim))
        action = self.act_fast(batch, deterministic)
        return (action[0] if single else action), state

    # ------------------------------------------------------------------ training
    def learn(
        self,
        total_steps: int | None = None,
        callback: Callable[[dict[str, Any]], Any] | None = None,
        run_dir: str | Path | None = None,
        progress: bool = False,
        **kwargs: Any,
    ) -> QCSANE:
        """Run Algorithm 1 (see :mod:`qcsane.train`) and return self."""
        from qcsane.train import Trainer

        Trainer(self, run_dir=run_dir, progress=progress, **kwargs).run(total_steps, callback)
        return self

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
        }

    def load_model_state(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.normalizer.load_state_dict(state["normalizer"])
        self.selected = int(state["selected"])

    def save(self, path: str | Path) -> Path:
        """Write the model to ``path`` atomically (a crash leaves the previous file intact)."""
        from qcsane.runio import atomic_write_bytes

        buf = io.BytesIO()
        torch.save(self.model_state(), buf)
        return atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: str | Path, device: str | None = None, env: str | gym.Env | None = None) -> QCSANE:
        """Load a saved model; with ``env``, refuse one whose spaces differ."""
        path = Path(path)
        if path.is_dir():
            path = path / "model_best.pt" if (path / "model_best.pt").exists() else path / "model_last.pt"
        if not path.exists():
            raise ModelError(f"no model at {path}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=False)
            if state.get("format") != MODEL_FORMAT:
                raise ModelError(f"{path}: unknown model format {state.get('format')!r}")
            config = Config.from_dict({**state["config"], **({"device": device} if device else {})})
            spec = SpaceSpec.from_dict(state["spec"])
        except ModelError:
            raise
        except Exception as exc:  # truncated, not a torch file, wrong structure
            raise ModelError(f"{path} is not a readable qcsane model: {exc}") from exc
        if env is not None:
            other = check_env_id(env) if isinstance(env, str) else space_spec(env)
            if (other.obs_dim, other.act_dim, other.act_high) != (spec.obs_dim, spec.act_dim, spec.act_high):
                raise ModelError(
                    f"model {path} was trained on {spec.env_id} (obs {spec.obs_dim}, act {spec.act_dim}); "
                    f"{other.env_id} has obs {other.obs_dim}, act {other.act_dim}"
                )
        agent = cls(spec, config)
        agent.load_model_state(state)
        return agent
