"""The single source of truth for every hyper-parameter: Table I of the paper as defaults.

How the math is executed (device, backend, threads) is not a hyper-parameter: see
:mod:`qcsane.runtime`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any

from qcsane.errors import ConfigError

__all__ = ["Config", "ConfigError", "PRESETS", "CHOICES", "field_docs"]

ACTORS = ("spiking", "mlp")
ACTIVATIONS = ("selu", "relu")
CRITIC_LOSSES = ("quantile", "quantile_per_head", "tqc", "mse")
FIRING_PENALTIES = ("off", "rate", "sops")


@dataclass
class Config:
    """Hyper-parameters of QC_SANE and its ablations (defaults: Table I and the published code)."""

    # --- schedule (Algorithm 1) ---
    epochs: int = 100
    """Number of epochs; the run lasts epochs * steps_per_epoch environment steps."""
    steps_per_epoch: int = 10_000
    """Environment steps per epoch (t_test): agents are tested and the winner selected after each."""
    start_steps: int = 10_000
    """Steps of uniformly random actions before the selected agent starts acting."""
    update_after: int = 1_000
    """Environment steps collected before the first gradient update."""
    update_every: int = 50
    """Steps between update rounds; each round runs update_every updates (one per step overall)."""
    replay_size: int = 1_000_000
    """Capacity of the replay buffer (transitions)."""
    batch_size: int = 256
    """Mini-batch size of every update."""
    # --- SAC ---
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak coefficient of the target critics: targ <- (1 - tau) targ + tau critic."""
    alpha: float = 0.2
    """Entropy coefficient alpha_e (fixed, as the paper; with alpha_auto its initial value)."""
    alpha_auto: bool = False
    """Learn alpha by SAC's automatic entropy tuning toward target_entropy_per_dim * dim(A) (off: the paper)."""
    target_entropy_per_dim: float = -1.0
    """Target entropy of a learned alpha per action dimension (SAC's default: -1, i.e. -dim(A))."""
    alpha_lr: float = 3e-4
    """Adam learning rate of log(alpha) when alpha_auto."""
    actor_lr: float = 1e-4
    """Adam learning rate of the action-mean path (encoder, spiking layers, decoder; MLP trunk)."""
    log_std_lr: float = 3e-4
    """Adam learning rate of the log-std network."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics."""
    # --- actor ---
    actor: str = "spiking"
    """Actor type: 'spiking' (PopSAN) or 'mlp' (plain SAC Gaussian actor)."""
    encoder_pop_dim: int = 10
    """Encoder neurons per observation dimension."""
    decoder_pop_dim: int = 10
    """Output-population neurons per action dimension."""
    mean_range: tuple[float, float] = (-3.0, 3.0)
    """Range over which the encoder receptive-field means are initialised evenly."""
    encoder_std: float = math.sqrt(0.15)
    """Initial standard deviation of the encoder receptive fields."""
    spike_ts: int = 5
    """Spike time steps per forward pass."""
    neuron: str = "lif"
    """Neuron model of the spiking layers: 'lif' (published), an import path 'module:Name', or a registered one."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer sizes of the spiking network, the log-std MLP and the critics."""
    activation: str = "selu"
    """Activation of every non-spiking hidden layer: 'selu' (normalised, QC_SANE) or 'relu'."""
    n_agents: int = 3
    """Number n of agents in the actor ensemble."""
    # --- sparse firing (beyond the paper; off by default) ---
    firing_penalty: str = "off"
    """Penalty on the actor's spikes in its loss: 'off' (the paper), 'rate' or 'sops' (losses.firing_penalty)."""
    firing_weight: float = 1.0
    """Weight lambda of the firing penalty in every agent's actor loss (when firing_penalty is not 'off')."""
    firing_target: float = 0.0
    """Level the penalty leaves free: a rate per neuron per time step ('rate'), SOPs per MLP MAC ('sops')."""
    # --- critics ---
    n_critics: int = 2
    """Number m of critics (and target critics)."""
    critic_loss: str = "quantile"
    """'quantile' (paper eq. 2-3), 'quantile_per_head', 'tqc' or 'mse' (plain SAC)."""
    quantiles: tuple[float, ...] = (0.1, 0.5, 0.9)
    """Quantile levels kappa of the critic heads (quantile and quantile_per_head losses)."""
    tqc_quantiles: int = 25
    """Atoms per critic for the 'tqc' loss (levels (2k+1)/(2c))."""
    drop_per_net: int = 2
    """Top target atoms dropped per critic for the 'tqc' loss."""
    # --- evaluation and normalisation ---
    num_test_episodes: int = 10
    """Deterministic test episodes n_e per agent at the end of every epoch."""
    obs_clip: float = 3.0
    """Normalised observations are clipped to [-obs_clip, obs_clip]."""
    norm_update_every: int = 50
    """Stored observations per block of the running mean/variance update."""
    max_ep_len: int = 1000
    """Cap on episode length (the env's own time limit applies too); a truncation, not a terminal."""
    # --- run ---
    seed: int = 0
    """Seed of torch, numpy, the action sampler and the environment resets."""

    def __post_init__(self) -> None:
        self.check_types()
        self.mean_range = tuple(float(x) for x in self.mean_range)  # type: ignore[assignment]
        self.hidden_sizes = tuple(int(x) for x in self.hidden_sizes)
        self.quantiles = tuple(float(x) for x in self.quantiles)
        self.validate()

    # ------------------------------------------------------------------ validation
    def check_types(self) -> None:
        """Raise ConfigError for a value of the wrong type (a field's type is its default's): integers
        integral (not 16.7, 1e21 or "5"), floats finite numbers, flags booleans, names strings, sequences
        of the element type. The CLI, the API and a sweep spec all pass through here."""
        for f in fields(self):
            value, default = getattr(self, f.name), f.default
            if isinstance(default, tuple):
                kind = type(default[0])
                if not isinstance(value, (list, tuple)) or not all(_is(v, kind) for v in value):
                    raise ConfigError(f"{f.name} must be a list of {_KINDS[kind]}, got {value!r}")
            elif not _is(value, type(default)):
                raise ConfigError(f"{f.name} must be {_KIND[type(default)]}, got {value!r}")

    def validate(self) -> None:
        """Raise ConfigError naming the first invalid field and the allowed values."""
        positive_ints = (
            "epochs steps_per_epoch update_every replay_size batch_size encoder_pop_dim "
            "decoder_pop_dim spike_ts n_agents n_critics tqc_quantiles num_test_episodes "
            "norm_update_every max_ep_len"
        ).split()
        for name in positive_ints:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        for name in ("start_steps", "update_after", "drop_per_net", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ConfigError(f"{name} must be a non-negative integer, got {value!r}")
        for name, allowed in CHOICES.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"{name} must be one of {', '.join(allowed)}; got {getattr(self, name)!r}")
        if self.actor == "spiking":
            from qcsane.neurons import neuron_model

            neuron_model(self.neuron)  # a ConfigError naming the registered models
        if not 0.0 <= self.gamma <= 1.0:
            raise ConfigError(f"gamma must be in [0, 1], got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ConfigError(f"tau must be in (0, 1], got {self.tau}")
        for name in ("alpha",):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.alpha_auto and not self.alpha > 0:
            raise ConfigError(f"alpha_auto learns log(alpha): the initial alpha must be > 0, got {self.alpha}")
        for name in ("actor_lr", "log_std_lr", "critic_lr", "alpha_lr", "encoder_std", "obs_clip"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if len(self.mean_range) != 2 or not self.mean_range[0] < self.mean_range[1]:
            raise ConfigError(f"mean_range must be two numbers (low, high) with low < high, got {self.mean_range}")
        if not self.hidden_sizes or any(h < 1 for h in self.hidden_sizes):
            raise ConfigError(f"hidden_sizes must be one or more positive integers, got {self.hidden_sizes}")
        if not self.quantiles or any(not 0.0 < k < 1.0 for k in self.quantiles):
            raise ConfigError(f"quantiles must be one or more levels kappa in (0, 1), got {self.quantiles}")
        if self.critic_loss == "tqc" and self.drop_per_net >= self.tqc_quantiles:
            raise ConfigError(
                f"drop_per_net must be smaller than tqc_quantiles ({self.tqc_quantiles}), got {self.drop_per_net}"
            )
        if self.firing_penalty != "off":
            if self.actor != "spiking":
                raise ConfigError(
                    f"firing_penalty {self.firing_penalty!r} needs a spiking actor (actor is {self.actor!r})"
                )
            if not self.firing_weight > 0:
                raise ConfigError(f"firing_weight must be > 0 when firing_penalty is on, got {self.firing_weight}")
        if self.firing_target < 0 or (self.firing_penalty == "rate" and self.firing_target >= 1):
            bounds = "in [0, 1)" if self.firing_penalty == "rate" else ">= 0"
            form, target = self.firing_penalty, self.firing_target
            raise ConfigError(f"firing_target must be {bounds} for firing_penalty {form!r}, got {target}")
        if self.batch_size > self.replay_size:
            raise ConfigError(f"batch_size ({self.batch_size}) must not exceed replay_size ({self.replay_size})")

    # ------------------------------------------------------------------ derived values
    @property
    def total_steps(self) -> int:
        """Environment steps of the whole run."""
        return self.epochs * self.steps_per_epoch

    @property
    def n_heads(self) -> int:
        """Outputs c of every critic network under the chosen loss."""
        if self.critic_loss == "mse":
            return 1
        if self.critic_loss == "tqc":
            return self.tqc_quantiles
        return len(self.quantiles)

    # ------------------------------------------------------------------ construction
    @classmethod
    def preset(cls, name: str, **overrides: Any) -> Config:
        """The named configuration of the paper's ablation, with field overrides."""
        if name not in PRESETS:
            raise ConfigError(f"preset must be one of {', '.join(PRESETS)}; got {name!r}")
        return cls.from_dict({**PRESETS[name], **overrides})

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Config:
        """Build from a mapping (JSON/YAML); unknown keys are refused by name."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"unknown config field(s): {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**values)

    def replace(self, **overrides: Any) -> Config:
        """A validated copy with some fields changed."""
        return self.from_dict({**self.to_dict(), **overrides})

    def differences(self, other: Config, ignore: tuple[str, ...] = ("epochs",)) -> list[str]:
        """'field (trained A, now B)' for every field but ``ignore`` where ``other`` differs from this one."""
        mine, theirs = self.to_dict(), other.to_dict()
        return [
            f"{k} (trained {mine[k]!r}, now {theirs[k]!r})" for k in mine if k not in ignore and mine[k] != theirs[k]
        ]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable mapping of every field."""
        out = dataclasses.asdict(self)
        for key, value in out.items():
            if isinstance(value, tuple):
                out[key] = list(value)
        return out


CHOICES: dict[str, tuple[str, ...]] = {
    "actor": ACTORS,
    "activation": ACTIVATIONS,
    "critic_loss": CRITIC_LOSSES,
    "firing_penalty": FIRING_PENALTIES,
}
"""The enumerated fields and their allowed values."""


_KIND = {int: "an integer", float: "a finite number", bool: "true or false", str: "a string"}
_KINDS = {int: "integers", float: "finite numbers"}


def _is(value: Any, kind: type) -> bool:
    """Whether ``value`` is a valid ``kind``: a bool is no number, an int is a float, a float is finite."""
    if kind is bool:
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    if kind is int:
        return isinstance(value, int)
    if kind is float:
        return isinstance(value, (int, float)) and math.isfinite(value)
    return isinstance(value, kind)


def epochs_for(total_steps: int, steps_per_epoch: int) -> int:
    """Epochs that cover ``total_steps`` (the last one may be partial: a run stops where its budget ends, untested)."""
    return max(1, -(-total_steps // steps_per_epoch))


def field_docs() -> dict[str, str]:
    """One-line docstring of every Config field, read from this module's source."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(Config))
    docs: dict[str, str] = {}
    body = tree.body[0].body  # type: ignore[attr-defined]
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
            docs[node.target.id] = str(nxt.value.value)  # type: ignore[union-attr]
    return docs


# The ablations of Fig. 4: each add-on is applied to PopSAN on its own; qc-sane has all three.
# qc-sane follows Table I (n = 3, kappa = {0.1, 0.5, 0.9}); the published repository's current head
# uses n = 4 and kappa = {0.1, 0.9, 0.2, 0.8}, which table2/table3.yaml cover as sensitivity settings.
PRESETS: dict[str, dict[str, Any]] = {
    "qc-sane": dict(actor="spiking", activation="selu", critic_loss="quantile", n_agents=3),
    "popsan": dict(actor="spiking", activation="relu", critic_loss="mse", n_agents=1),
    "popsan-selu": dict(actor="spiking", activation="selu", critic_loss="mse", n_agents=1),
    "popsan-quantile": dict(actor="spiking", activation="relu", critic_loss="quantile", n_agents=1),
    "popsan-ensemble": dict(actor="spiking", activation="relu", critic_loss="mse", n_agents=3),
    "sac": dict(actor="mlp", activation="relu", critic_loss="mse", n_agents=1, actor_lr=3e-4),
    # Beyond the paper (issue: what QC_SANE's parts do): QC_SANE with one change each.
    "qc-sane-per-head": dict(actor="spiking", activation="selu", critic_loss="quantile_per_head", n_agents=3),
    "qc-sane-alpha": dict(actor="spiking", activation="selu", critic_loss="quantile", n_agents=3, alpha_auto=True),
    # QC_SANE without its quantile critic (PopSAN + SELU + ensemble): the leave-one-out test of the
    # add-on that the single add-ons implicate (docs/results/ablation.md).
    "qc-sane-mse": dict(actor="spiking", activation="selu", critic_loss="mse", n_agents=3),
    # The quantile mechanism (issue: the paper's claims tested): TQC's mean-consistent quantiles
    # (25 atoms per critic, sb3-contrib's defaults) in place of eq. 2-3. drop_per_net 2 is TQC's
    # truncation; 0 keeps every atom (a distributional critic with no overestimation control).
    "popsan-tqc": dict(actor="spiking", activation="relu", critic_loss="tqc", n_agents=1, drop_per_net=2),
    "popsan-tqc-nodrop": dict(actor="spiking", activation="relu", critic_loss="tqc", n_agents=1, drop_per_net=0),
    # QC_SANE with TQC's critic: the paper's stated future work.
    "qc-sane-tqc": dict(actor="spiking", activation="selu", critic_loss="tqc", n_agents=3, drop_per_net=2),
}
