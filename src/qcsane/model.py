"""The QC_SANE model, the meaning only: the ensemble of agents, the critics, one plain update, acting, selection.

:class:`Model` knows the environment only through its spaces (:class:`~qcsane.envs.SpaceSpec`);
the training loop drives it from above (:mod:`qcsane.train`, and :class:`qcsane.QCSANE`,
which adds ``learn``). How it runs fast (compiled kernels or the whole update compiled,
CUDA graphs, bf16 products, NumPy acting on a CPU copy) is its :class:`~qcsane.runtime.Runtime`,
given when it is built and composed by :func:`qcsane.accelerate.execution`; nothing is assigned
over a built model. It acts through one object, :attr:`Model.policy` (:mod:`qcsane.acting`).
Constructing a model changes no process-wide state, except what the runtime's precision needs.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from torch import Tensor
from torch.func import functional_call

from qcsane import losses
from qcsane.acting import Acting
from qcsane.buffer import RunningNormalizer
from qcsane.config import Config
from qcsane.envs import EnvLike, SpaceSpec
from qcsane.errors import ModelError, StudyError
from qcsane.fast.mode import plain_scope
from qcsane.files import Fence, atomic_write_bytes, sealed
from qcsane.model_file import MODEL_FORMAT, STATE, read_model
from qcsane.neurons import neuron_model
from qcsane.nn.actors import Actor, MLPActor, SpikingActor
from qcsane.nn.critics import CriticEnsemble
from qcsane.rundir.zoo import TRAINING_ONLY
from qcsane.runtime import Runtime
from qcsane.synapses import sops_per_mac

M = TypeVar("M", bound="Model")
Policy = Callable[[Tensor], Tensor]
"""Normalised observations [B, obs] -> actions [B, act] (:meth:`Model.differentiable`)."""
Value = Callable[[Tensor, Tensor], Tensor]
"""Normalised observations [B, obs] and actions [B, act] -> the critics' value [B]."""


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
            neuron_model(config.neuron),
            rate_grad=config.firing_penalty != "off",
        )
    return MLPActor(config.n_agents, spec.obs_dim, spec.act_dim, limit, config.hidden_sizes, config.activation)


class Model:
    """Soft actor-critic with an ensemble of (spiking) actors and quantile critics: the networks and their update.

    The initial weights are a function of ``config.seed`` alone (drawn from torch's generator
    seeded with it, which is then restored): the trainer continues that generator's stream
    (:attr:`init_rng_state`), so a run is a function of its config. ``runtime`` records how
    the model runs (plain eager torch when none is given); it is not part of the model and is not
    saved with it.
    """

    def __init__(
        self,
        spec: SpaceSpec,
        config: Config | None = None,
        device: str | torch.device = "cpu",
        runtime: Runtime | None = None,
    ) -> None:
        self.config = config or Config()
        self.spec = spec
        self.env_id = self.spec.env_id
        self.device = torch.device(device)
        self.runtime = Runtime(device=str(self.device), backend="stacked", acting="torch")
        c, s = self.config, self.spec
        with torch.random.fork_rng(devices=[]):  # the global generator is left as it was
            torch.default_generator.manual_seed(c.seed)  # the CPU generator only: the networks start on the CPU
            self.actor = build_actor(c, s).to(self.device)
            critic_args = (c.n_critics, s.obs_dim, s.act_dim, c.hidden_sizes, c.n_heads, c.activation)
            self.critic = CriticEnsemble(*critic_args).to(self.device)
            self.critic_target = CriticEnsemble(*critic_args).to(self.device)
            self.init_rng_state: Tensor | None = torch.get_rng_state()
            """The generator's state after the initialisation: where a fresh run's stream continues."""
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.kappa = torch.tensor(c.quantiles, device=self.device)
        self.sops_weights = self._sops_weights(torch.float32)
        self.normalizer = RunningNormalizer(s.obs_dim, c.norm_update_every, c.obs_clip)
        # SAC's automatic entropy tuning (alpha_auto): log(alpha) is learned; else alpha is the constant c.alpha
        self.log_alpha: Tensor | None = None
        if c.alpha_auto:
            # shape (1,), not a scalar: inside torch.compile the single-tensor Adam silently skips a
            # 0-dim tensor (torch 2.13, CPU); fused Adam as for every other parameter
            self.log_alpha = torch.full((1,), math.log(c.alpha), device=self.device, requires_grad=True)
        self.target_entropy = c.target_entropy_per_dim * s.act_dim
        # the selected agent as data (a tensor the update reads), so a compiled update serves every agent
        self._selected_index = torch.zeros(1, dtype=torch.long, device=self.device)
        self._selected = 0
        self.steps_trained: int | None = 0
        """Environment steps of training behind these weights (the trainer sets it; saved, shown by
        exports); None for a model saved before qcsane recorded it."""
        self.updates: int | None = 0
        """Gradient updates this model has had (None: a file from before they were recorded, and no steps)."""
        self.update_compiled = False
        """Whether this process has run the model's (compiled) update once: the trainer announces the compile."""
        self.quantization: dict[str, Any] | None = None
        """How :func:`qcsane.deploy.quantize.quantize_actor` rounded the acting path's weights (None: float32)."""
        self._build_optimizers()
        self.policy = Acting(self, numpy=runtime is not None and runtime.acting == "numpy")
        """How the model acts (:mod:`qcsane.acting`): SB3's predict, the torch forward, the one fast path."""
        self.step_fn: Callable[[dict[str, Tensor], dict[str, Tensor]], dict[str, Tensor]] = self.update_step
        """What :meth:`update` calls: :meth:`update_step`, or its runtime's execution of it."""
        if runtime is not None:
            from qcsane.accelerate import execution

            self.step_fn, self.runtime = execution(self, runtime)

    @property
    def selected(self) -> int:
        """The agent that acts and gives a' for the critics' target (follow the winner)."""
        return self._selected

    @selected.setter
    def selected(self, agent: int) -> None:
        self._selected = int(agent)
        self._selected_index.fill_(self._selected)

    def agent(self, agent: int | None = None) -> int:
        """``agent``, or the selected one when None; refused (one line) when it is not one of this model's."""
        agent = self._selected if agent is None else agent
        if not 0 <= agent < self.config.n_agents:
            raise StudyError(f"agent must be in 0..{self.config.n_agents - 1}, got {agent}")
        return agent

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
        self.sops_weights = self._sops_weights(dtype)
        if self.log_alpha is not None:
            self.log_alpha = self.log_alpha.detach().to(dtype).requires_grad_(True)
        self._build_optimizers()
        self.policy.reset()
        return self

    def _sops_weights(self, dtype: torch.dtype) -> Tensor | None:  # per population; None: no spikes
        weights = sops_per_mac(self.spec.obs_dim, self.spec.act_dim, self.config)
        return torch.tensor(weights, device=self.device, dtype=dtype) if self.config.actor == "spiking" else None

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
        return self.step_fn(b, noise)

    def update_step(self, b: dict[str, Tensor], noise: dict[str, Tensor]) -> dict[str, Tensor]:
        """The update on tensors, a plain function of the model's state and its inputs (what compile wraps)."""
        c = self.config
        obs, act, next_obs = b["obs"], b["act"], b["next_obs"]
        # fixed: the paper's constant; learned: this update's value, a constant of the losses below
        alpha: float | Tensor = c.alpha if self.log_alpha is None else self.log_alpha.detach().exp()

        # Critics: y = r + gamma (1 - d) (min_j mean_k Qbar_j^k(s', a') - alpha log pi(a'|s'))
        with torch.no_grad():
            next_act, next_logp = self.actor(next_obs.unsqueeze(0), eps=noise["next"], member=self._selected_index)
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
        rates = self.actor.population_rates  # this pass's, [n, populations]; with gradient under a firing penalty
        counts, slots = self.actor.spike_counts, self.actor.spike_slots
        penalty = None
        if c.firing_penalty != "off" and rates is not None:
            form, weight, target = c.firing_penalty, c.firing_weight, c.firing_target
            penalty = losses.firing_penalty(rates, form, weight, target, self.sops_weights)
        self.actor_opt.zero_grad(set_to_none=True)
        torch.autograd.backward(loss_pi if penalty is None else loss_pi + penalty, inputs=self.actor_params)
        self.actor_opt.step()
        if self.log_alpha is not None and self.alpha_opt is not None:
            loss_alpha = losses.alpha_loss(self.log_alpha, logp.detach(), self.target_entropy)
            self.alpha_opt.zero_grad(set_to_none=True)
            loss_alpha.backward()
            self.alpha_opt.step()

        with torch.no_grad():  # Polyak: targ <- targ + tau (critic - targ)
            for targ, critic in zip(self.target_params, self.critic_params):
                targ.lerp_(critic, c.tau)
        stats = {
            "loss_q": loss_q.detach(),
            "loss_pi": loss_pi.detach() / n,
            "q": heads.detach().mean(),
            "logp": logp.detach().mean(),
        }
        if rates is not None and counts is not None and self.sops_weights is not None:
            # every agent's spikes over all its slots: the mean of the spikes themselves, to the last bit
            per_population = [total / (n * slot) for total, slot in zip(counts.detach().sum(0), slots)]
            stats["firing_rate_encoder"] = per_population[0]
            for i in range(1, len(per_population)):  # the LIF layers: hidden ones, then the output
                stats[f"firing_rate_layer{i - 1}"] = per_population[i]
            stats["sops_per_mac"] = (rates.detach().to(self.sops_weights.dtype) @ self.sops_weights).mean()
            if penalty is not None:
                stats["firing_penalty"] = penalty.detach() / n
        return stats

    def select(self, returns: Any) -> int:
        """Follow the winner: the agent with the highest test return acts from now on."""
        returns = np.asarray(returns, dtype=np.float64)
        if returns.shape != (self.config.n_agents,):
            raise ModelError(f"select needs one return per agent ({self.config.n_agents}), got shape {returns.shape}")
        self.selected = int(np.argmax(returns))
        return self.selected

    # ------------------------------------------------------------------ acting (one object: self.policy)
    def act(self, obs: np.ndarray, deterministic: bool, agent: int | None = None) -> np.ndarray:
        """Actions [B, act] of one agent (default: the selected) for normalised obs [B, obs] (the torch forward)."""
        return self.policy.forward(obs, deterministic, agent)

    def act_all(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions [n, B, act] of every agent, agent i on normalised obs[i] ([n, B, obs])."""
        return self.policy.every(obs, deterministic)

    def act_fast(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """The selected agent's actions for normalised obs [B, obs] by the policy's fast path (training, predict)."""
        return self.policy(obs, deterministic)

    @property
    def predict(self) -> Callable[..., tuple[np.ndarray, Any]]:
        """Stable-Baselines3's ``predict(observation, state=None, episode_start=None, deterministic=False)``: raw
        observation(s) -> (action(s) in the environment's units, state); :meth:`qcsane.acting.Acting.predict`."""
        return self.policy.predict

    def differentiable(self, agent: int | None = None) -> tuple[Policy, Value]:
        """One agent's deterministic policy and the critics' value, as differentiable functions of the input.

        ``policy(z)``: normalised observations [B, obs] -> actions [B, act] in the policy's space;
        ``value(z, a)``: the value the actor maximises (:func:`qcsane.losses.actor_values`) [B].
        Gradients reach the observation (the spiking path's written-out backward carries it), never
        the parameters (they enter as constants). Evaluated eagerly with float32 products
        (:func:`qcsane.fast.mode.plain_scope`) in the model's dtype: what the attacks follow.
        """
        idx = self.agent(agent)
        frozen = {
            name: {k: v.detach() for k, v in net.named_parameters()}
            for name, net in (("actor", self.actor), ("critic", self.critic))
        }

        def policy(z: Tensor) -> Tensor:
            with plain_scope():
                x = z.to(self.dtype).unsqueeze(0)
                kwargs = {"deterministic": True, "with_logprob": False, "member": idx}
                return functional_call(self.actor, frozen["actor"], (x,), kwargs)[0][0]

        def value(z: Tensor, action: Tensor) -> Tensor:
            with plain_scope():
                heads = functional_call(self.critic, frozen["critic"], (z.to(self.dtype), action.to(self.dtype)))
            return losses.actor_values(heads, self.config.critic_loss)

        return policy, value

    # ------------------------------------------------------------------ persistence
    def model_state(self) -> dict[str, Any]:
        """Everything needed to act and to keep training (not the replay buffer): the :data:`STATE` parts."""
        return {
            "format": MODEL_FORMAT,
            "config": self.config.to_dict(),
            "spec": self.spec.to_dict(),
            **{part.name: part.get(self) for part in STATE},
        }

    def load_model_state(self, state: dict[str, Any]) -> None:
        """Put a :meth:`model_state` back, part by part; a slim one (a zoo entry's) has no training-only parts."""
        slim = bool(state.get("slim"))  # no target critics, no optimiser state (rundir/zoo.py)
        for part in STATE:
            if slim and part.name in TRAINING_ONLY:
                if part.name == "critic_target":  # targets start equal to the critics, as in a new model
                    part.put(self, state["critic"])
                continue
            part.put(self, state.get(part.name))
        self.policy.updated()

    def save(self, path: str | Path, fence: Fence | None = None) -> Path:
        """Write the model to ``path`` atomically (a crash leaves the previous file intact); ``fence`` is asked
        right before the file replaces the old one (:func:`qcsane.files.atomic_write`)."""
        buf = io.BytesIO()
        torch.save(self.model_state(), buf)
        return atomic_write_bytes(Path(path), sealed(buf.getvalue()), fence)  # its SHA-256 inside: checked on load

    @classmethod
    def load(
        cls: type[M],
        path: str | Path,
        device: str | None = None,
        env: EnvLike | None = None,
        runtime: Runtime | None = None,
    ) -> M:
        """Load a saved model (a file, a run directory's best model, a zoo entry) onto a device ('auto': CUDA when
        available), built with ``runtime`` (default: plain eager torch). With ``env`` (an id, an instance or a
        factory), refuse one whose spaces differ.
        """
        spec, config, state = read_model(path, env)
        runtime = runtime.replace(device=device) if runtime is not None else None
        where = runtime.torch_device() if runtime is not None else Runtime(device=device or "auto").torch_device()
        model = cls(spec, config, where, runtime)
        model.load_model_state(state)
        return model
