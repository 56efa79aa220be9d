"""PopSAN's neurons, defined once: a neuron model is one definition of its state, step, reset and surrogate.

A neuron model (:class:`Neuron`) says everything every execution path needs: its state
(:meth:`~Neuron.initial`), one time step (:meth:`~Neuron.step`, written with plain
arithmetic so it accepts torch tensors, differentiable through :func:`fire`'s surrogate,
and NumPy arrays alike), the rectangular surrogate gradient around its threshold, its NIR
node where NIR has one (:meth:`~Neuron.nir_node`) and what it records in exports
(:meth:`~Neuron.describe`). A model is chosen by ``Config.neuron``: a name in
:data:`NEURON_MODELS`, or the import path ``module:Name`` of a model of the user's, imported in every
process that builds the config (docs/architecture.md, "Adding a neuron"); :func:`register_neuron`
adds a name in one process. The published current-based LIF (:class:`NeuronConstants`) also has a fused fast
path (:mod:`qcsane.fast.spiking`, a hand-written adjoint) that tests hold equal to its plain
autograd form; any other model runs on autograd everywhere (training, acting, attacks,
energy, ONNX). :mod:`qcsane.reference` writes the LIF out again on purpose, independently,
as the specification the fast paths are tested against.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, TypeVar

import numpy as np
import torch

Array = TypeVar("Array", torch.Tensor, np.ndarray)
State = tuple[Any, ...]


class _SurrogateSpike(torch.autograd.Function):
    """H(v - th) forward; the rectangular surrogate 1[|v - th| < window] backward."""

    @staticmethod
    def forward(ctx, volt: torch.Tensor, threshold: float, window: float) -> torch.Tensor:  # type: ignore[override]
        ctx.save_for_backward(volt)
        ctx.constants = (threshold, window)
        return volt.gt(threshold).to(volt.dtype)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        (volt,) = ctx.saved_tensors
        threshold, window = ctx.constants
        return grad * ((volt - threshold).abs() < window).to(grad.dtype), None, None


def fire(volt: Array, threshold: Any, window: float) -> Array:
    """A spike where ``volt`` exceeds ``threshold``: with the rectangular surrogate gradient under autograd.

    ``threshold`` may be a number or, for an adaptive neuron, an array like ``volt`` (its gradient is
    then not followed, as usual for an adaptive threshold).
    """
    if isinstance(volt, torch.Tensor) and torch.is_grad_enabled() and volt.requires_grad:
        if isinstance(threshold, torch.Tensor):
            return _SurrogateSpike.apply(volt - threshold.detach(), 0.0, window)
        return _SurrogateSpike.apply(volt, float(threshold), window)
    if isinstance(volt, torch.Tensor):
        return volt.gt(threshold).to(volt.dtype)
    return (volt > threshold).astype(volt.dtype)


@dataclass(frozen=True)
class Neuron:
    """A spiking neuron model of the hidden and output populations; subclass it to add one.

    The encoder (regular-spike neurons with a subtractive reset) is PopSAN's and shared by every
    model: its threshold is here too. A subclass defines :meth:`initial` and :meth:`step` with plain
    arithmetic (``+ - *`` and :func:`fire`), so one definition serves autograd and NumPy.
    """

    surrogate_window: float = 0.5
    """Half-width of the rectangular surrogate gradient around the threshold."""
    encoder_threshold: float = 0.999
    """Threshold (and subtractive reset) of the regular-spike encoder neurons."""

    name = "neuron"
    """The name :data:`NEURON_MODELS` knows it by (``Config.neuron``)."""
    fast = False
    """Whether :mod:`qcsane.fast.spiking`'s fused kernels implement it (only the published LIF; a subclass
    that redefines :meth:`initial` or :meth:`step` loses it unless it says otherwise)."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "fast" not in cls.__dict__ and ("step" in cls.__dict__ or "initial" in cls.__dict__):
            cls.fast = False  # the fused kernels compute the LIF, not this step

    leak_ops_per_step = 2
    """Multiplications a neuron makes per time step besides its input (the energy estimate counts them)."""

    def initial(self, syn: Array) -> State:
        """The state before an action's first time step, shaped like one step's input ``syn``."""
        raise NotImplementedError

    def step(self, state: State, syn: Array) -> tuple[State, Array]:
        """One time step given the synaptic input ``syn`` = W x_t + b: (the new state, its spikes)."""
        raise NotImplementedError

    def nir_node(self, size: int, dt: float) -> Any | None:
        """Its NIR node for ``size`` neurons at time step ``dt`` (None: NIR has no such primitive)."""
        return None

    def describe(self) -> dict[str, Any]:
        """Its name and constants, as the exports record them."""
        return {"neuron_model": self.name, **{k: float(v) for k, v in asdict(self).items()}}


@dataclass(frozen=True)
class NeuronConstants(Neuron):
    """The published current-based LIF neuron (PopSAN), its constants named after their physics."""

    current_decay: float = 0.5
    """Synaptic current kept from one step to the next."""
    voltage_decay: float = 0.75
    """Membrane voltage kept from one step to the next (before the reset by a spike)."""
    threshold: float = 0.5
    """Membrane voltage above which a LIF neuron spikes."""

    name = "lif"
    fast = True

    def initial(self, syn: Array) -> State:
        zero = zeros_like(syn)
        return zero, zero, zero

    def step(self, state: State, syn: Array) -> tuple[State, Array]:
        cur, volt, fired = lif_step(state[0], state[1], state[2], syn, self)
        return (cur, volt, fired), fired

    def nir_node(self, size: int, dt: float) -> Any:
        import nir

        one = np.ones(size, dtype=np.float32)
        tau_syn, tau_mem = dt / (1.0 - self.current_decay), dt / (1.0 - self.voltage_decay)
        return nir.CubaLIF(
            tau_syn=tau_syn * one,
            tau_mem=tau_mem * one,
            r=(tau_mem / dt) * one,
            v_leak=0.0 * one,
            v_threshold=self.threshold * one,
            v_reset=0.0 * one,
            w_in=(tau_syn / dt) * one,
            metadata={
                "dt": dt,
                "integration": "forward Euler",
                "update_order": "current, then voltage from the new current, then spike and reset",
                "current_decay": float(self.current_decay),
                "voltage_decay": float(self.voltage_decay),
                "threshold": float(self.threshold),
                "v_reset": 0.0,
            },
        )


NEURONS = NeuronConstants()
"""The published LIF with its published constants."""

NEURON_MODELS: dict[str, Callable[[], Neuron]] = {"lif": NeuronConstants}
"""``Config.neuron`` names -> a function making the neuron model."""


def register_neuron(name: str, make: Callable[[], Neuron]) -> None:
    """Make ``Config(neuron=name)`` build spiking actors of ``make()``'s neurons (in this process: a model
    saved with it loads where it is registered again)."""
    if not name or not isinstance(name, str):
        raise ValueError(f"a neuron model needs a name, got {name!r}")
    if not isinstance(make(), Neuron):
        raise TypeError(f"register_neuron({name!r}, ...) must make a qcsane.neurons.Neuron")
    NEURON_MODELS[name] = make


def neuron_model(name: str) -> Neuron:
    """The neuron model ``Config.neuron`` names: a registered name, or an import path ``module:Name``.

    An import path (``mypkg.neurons:Izhikevich``: a :class:`Neuron` subclass, or a function returning a
    neuron) is imported wherever a config naming it is built: the command line, sweep workers, Ray tasks
    and the loading of a saved model all reach the user's neuron without registering it in each process.
    """
    from qcsane.errors import ConfigError

    if name not in NEURON_MODELS and ":" in name:
        NEURON_MODELS[name] = _imported(name)
    if name not in NEURON_MODELS:
        raise ConfigError(
            f"unknown neuron model {name!r} (known: {', '.join(sorted(NEURON_MODELS))}); a model of your own "
            "is named by its import path, module:Name (every process imports it), or registered with "
            "qcsane.neurons.register_neuron before a config or model names it"
        )
    return NEURON_MODELS[name]()


def _imported(path: str) -> Callable[[], Neuron]:
    """``module:Name`` imported, as a function making the neuron, or a ConfigError saying what is wrong."""
    import importlib

    from qcsane.errors import ConfigError

    module_name, _, attr = path.partition(":")
    if not module_name or not attr:
        raise ConfigError(f"neuron {path!r}: an import path is module:Name, e.g. mypkg.neurons:Izhikevich")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ConfigError(
            f"neuron {path!r}: cannot import {module_name!r} ({exc}); it must be importable in every process "
            "that trains or loads the model (installed, or on PYTHONPATH)"
        ) from None
    make: Any = module
    for part in attr.split("."):
        make = getattr(make, part, None)
        if make is None:
            raise ConfigError(f"neuron {path!r}: module {module_name!r} has no {attr!r}")
    made = make() if callable(make) else None
    if not isinstance(made, Neuron):
        raise ConfigError(
            f"neuron {path!r}: {attr} must be a qcsane.neurons.Neuron subclass or a function returning one, "
            f"got {type(made).__name__ if callable(make) else type(make).__name__}"
        )
    return make  # type: ignore[return-value]


def heaviside(x: Array, threshold: float) -> Array:
    """1 where x > threshold, else 0, in x's dtype (a spike)."""
    if isinstance(x, torch.Tensor):
        return x.gt(threshold).to(x.dtype)
    return (x > threshold).astype(x.dtype)


def zeros_like(x: Array) -> Array:
    """Zeros shaped and typed like x (a torch tensor or a NumPy array)."""
    return torch.zeros_like(x) if isinstance(x, torch.Tensor) else np.zeros_like(x)


def _exp(x: Any) -> Any:
    return torch.exp(x) if isinstance(x, torch.Tensor) else np.exp(x)


def receptive_fields(obs: Array, mean: Array, std: Array) -> Array:
    """Gaussian receptive-field activity a = exp(-(o - mean)^2 / 2 std^2), flattened per observation.

    obs [..., B, obs_dim]; mean, std [..., obs_dim, pop] -> [..., B, obs_dim * pop].
    """
    act = _exp(-(1.0 / 2.0) * (obs[..., None] - mean[..., None, :, :]) ** 2 / std[..., None, :, :] ** 2)
    return act.reshape(*act.shape[:-2], -1)


def encoder_step(volt: Array, act: Array, c: Neuron = NEURONS) -> tuple[Array, Array]:
    """One step of the regular-spike encoder: v += a; s = H(v - th); v -= th s. Returns (v, s).

    Under autograd the spike's gradient passes straight through (ds/dv = 1), as published.
    """
    volt = volt + act
    fired = heaviside(volt, c.encoder_threshold)
    if isinstance(volt, torch.Tensor) and torch.is_grad_enabled() and volt.requires_grad:
        fired = fired + (volt - volt.detach())  # the value of H, the gradient of the identity
    return volt - fired * c.encoder_threshold, fired


def population_decode(rates: Array, weight: Array, bias: Array) -> Array:
    """The population decoder: each action a weighted sum of its neurons' firing rates, plus a bias.

    rates [..., act_dim, pop], weight [..., act_dim, pop], bias [..., act_dim] (broadcasting) -> [..., act_dim];
    published as a grouped Conv1d with one group per action.
    """
    return (rates * weight).sum(-1) + bias


def lif_step(
    cur: Array,
    volt: Array,
    spike: Array,
    syn: Array,
    c: NeuronConstants = NEURONS,
    register: Callable[[Array], Array] | None = None,
) -> tuple[Array, Array, Array]:
    """One step of the current-based LIF neuron as published; ``syn`` = W x_t + b.

    c_t = 0.5 c_{t-1} + syn_t;  v_t = 0.75 v_{t-1} (1 - s_{t-1}) + c_t;  s_t = H(v_t - 0.5).
    Returns the new (current, voltage, spike); under autograd the spike has the rectangular surrogate
    gradient and the reset carries gradient to s_{t-1}, as published (the fused kernels write it out).
    ``register`` (None: exact) rounds the current and the voltage as they are stored, before the
    threshold sees the voltage: a chip's fixed-point state (:mod:`qcsane.deploy.quantize`).
    """
    cur = cur * c.current_decay + syn
    if register is not None:
        cur = register(cur)
    volt = volt * c.voltage_decay * (1.0 - spike) + cur
    if register is not None:
        volt = register(volt)
    return cur, volt, fire(volt, c.threshold, c.surrogate_window)
