"""Adversarial observations: the acting agent's input perturbed within an epsilon-ball, the env's state untouched.

The threat model of SA-MDP (Zhang et al., NeurIPS 2020): at every step the attacker
replaces the normalised observation z (the network's input, after the normaliser and its
clipping) by z~ with ||z~ - z||_inf <= eps: eps is in normalised units, per dimension (1 is
one running standard deviation of that dimension). The environment steps on the true state.

Methods (``METHODS``), each a search for delta in the ball that maximises an objective:

* ``random``: one delta uniform in the ball per step (no objective; the floor any attack must beat);
* ``mad``: maximal action difference, ||pi(z + delta) - pi(z)||^2, by projected gradient
  ascent from ``restarts`` random points of the ball (signed steps of STEP_FACTOR eps / steps,
  projection onto the ball, the best iterate of all kept);
* ``critic``: the critic-guided attack (Pattanaik et al. 2018): lower the agent's own
  critics' value at the true state of the action chosen on the perturbed one,
  -min_j mean_k Q_j^k(z, pi(z + delta)), by the same projected gradient ascent;
* ``sarsa``: robust Sarsa (:mod:`qcsane.studies.attacks.robust_sarsa`): the critic attack on the
  deterministic policy's own action value, learned from its clean episodes with a robustness
  regulariser, instead of the training critics (which value the stochastic policy);
* ``rs``: random search on an objective (``objective``: mad, critic or sarsa): the best of
  ``samples`` candidates, random vertices of the ball then coordinate flips from the best, no gradient;
* ``spsa``: SPSA (Spall 1992) on an objective: the gradient estimated from ``spsa_samples``
  pairs of Rademacher probes (``samples`` unless set), then the same projected steps; no gradient either.

Gradients are those of the published structure (:mod:`qcsane.reference`: the surrogate
gradient training uses, straight through the encoder's spikes, for the spiking actor; plain
autograd for the MLP actor). A spiking actor can look robust only because its surrogate
gradient misleads the attacker (gradient masking), so each gradient attack has a
gradient-free twin on the same objective (rs, spsa) and :func:`strongest` reports, per
objective and eps, the lower return of the two. Cost per action: mad, critic and sarsa
``steps`` forward and backward passes (sarsa after its fit, once per grid); rs ``samples``
forward passes; spsa ``steps * 2 * spsa_samples`` forward passes (:meth:`AttackSettings.passes`).
The searches themselves are in :mod:`qcsane.studies.attacks.search` (each step's candidates in one pass)
and :mod:`qcsane.studies.attacks.search_plain` (one candidate per pass: the same attack, to read).
Each cell records the share of attacked states whose action the attack changed and, for the
gradient attacks, the share where every gradient was exactly zero (the study's masking check,
:mod:`qcsane.studies.attacks.protocol`, which also runs grids on a model and picks the strongest).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torch import Tensor

from qcsane.envs import EnvLike, EnvSource, env_source
from qcsane.errors import StudyError
from qcsane.evaluation import Episode, run_episodes
from qcsane.files import git_commit
from qcsane.model import Model, Policy, Value
from qcsane.seeds import SeedStream, derive_seed
from qcsane.studies.attacks import search, search_plain
from qcsane.studies.attacks.robust_sarsa import DEFAULT_SARSA, SarsaSettings, robust_sarsa_critic
from qcsane.studies.attacks.search import Objective, RowNoise, autograd, tile
from qcsane.studies.defaults import ATTACK, GRADIENT_FREE, METHODS, OBJECTIVES

Critic = Value  # (z, action) -> value [B]; z [B, obs] -> action [B, act] is a Policy


@dataclass(frozen=True)
class AttackSettings:
    """How hard each attack searches."""

    steps: int = ATTACK["steps"]
    """Projected steps of mad, critic, sarsa and spsa."""
    samples: int = ATTACK["samples"]
    """Candidates of rs; probe pairs per step of spsa."""
    objective: str = ATTACK["objective"]
    """What rs and spsa maximise: mad, critic or sarsa."""
    restarts: int = ATTACK["restarts"]
    """Random starts of the projected gradient attacks (mad, critic, sarsa); the best over all is kept."""
    spsa_samples: int | None = ATTACK["spsa_samples"]
    """Probe pairs per step of spsa; None: ``samples`` (the field protocol's 2 give PGD's budget, 80 at 20 steps)."""

    @property
    def probes(self) -> int:
        """The probe pairs spsa draws at each step."""
        return self.samples if self.spsa_samples is None else self.spsa_samples

    def check(self) -> None:
        if min(self.steps, self.samples, self.restarts, self.probes) < 1:
            raise StudyError(
                f"steps, samples, restarts and spsa_samples must be at least 1, got {self.steps}, {self.samples}, "
                f"{self.restarts}, {self.spsa_samples}"
            )
        if self.objective not in OBJECTIVES:
            raise StudyError(f"objective must be one of {', '.join(OBJECTIVES)}, got {self.objective!r}")

    def passes(self, method: str) -> int:
        """Evaluations of the objective (a gradient counting as one) per action: the attack's budget."""
        base = method_of(method)
        if base == "random":
            return 0
        if base == "rs":
            return self.samples
        if base == "spsa":
            return 2 * self.probes * self.steps
        return self.steps * self.restarts


def method_of(name: str) -> str:
    """The attack a cell ran: ``sarsa:0.02:0.1`` (one setting of a robust Sarsa scan) is ``sarsa``."""
    return name.split(":", 1)[0]


def objective_of(method: str, settings: AttackSettings) -> str | None:
    """The objective a method maximises (None for random)."""
    base = method_of(method)
    return None if base == "random" else settings.objective if base in GRADIENT_FREE else base


def make_objective(name: str, policy: Policy, critic: Critic | None, z: Tensor, clean: Tensor) -> Objective:
    """The objective at the states z [B, obs] (clean: policy(z)), of k copies of perturbed states [k * B, obs]
    (copy-major)."""
    if name == "mad":
        return lambda zt: (policy(zt) - tile(clean, len(zt))).pow(2).sum(-1)
    if critic is None:
        need = "the model's critics" if name == "critic" else "robust Sarsa's learned Q"
        raise StudyError(f"the {name} attack needs {need}")
    return lambda zt: -critic(tile(z, len(zt)), policy(zt))  # critic and sarsa: one objective, two value functions


def search_forms() -> ModuleType:
    """The searches :func:`perturb` runs: batched (the default) or ``QCSANE_ATTACK_SEARCH=plain``, one
    candidate per pass (:mod:`qcsane.studies.attacks.search_plain`); the two give the same attack."""
    name = os.environ.get("QCSANE_ATTACK_SEARCH", "batched")
    if name not in ("batched", "plain"):
        raise StudyError(f"QCSANE_ATTACK_SEARCH must be batched or plain, got {name!r}")
    return search if name == "batched" else search_plain


def perturb(
    method: str,
    z: np.ndarray,
    eps: float,
    policy: Policy,
    critic: Critic | None,
    settings: AttackSettings,
    rng: np.random.Generator | Sequence[np.random.Generator],
    stats: dict[str, float] | None = None,
) -> np.ndarray:
    """The attacked network input z~ for normalised observations z [B, obs] (eps = 0: z itself).

    ``rng``: one generator per row (a batch of episodes, each its own stream: each row is attacked as it
    would be alone) or one for all. ``stats`` (optional) accumulates ``states``, ``changed`` (rows whose
    deterministic action the attack changed) and, for the gradient attacks, ``zero_gradient``
    (see :func:`qcsane.studies.attacks.search.pgd`).
    """
    base = method_of(method)
    if base not in METHODS:
        raise StudyError(f"unknown attack {method!r}; choose from {', '.join(METHODS)}")
    if eps < 0:
        raise StudyError(f"eps must be at least 0, got {eps}")
    if eps == 0:
        return z
    x = torch.as_tensor(np.asarray(z, dtype=np.float64))  # the ball in float64; the networks cast to theirs
    rngs = [rng] * len(x) if isinstance(rng, np.random.Generator) else list(rng)
    if len(rngs) != len(x):
        raise StudyError(f"perturb: one generator per row, got {len(rngs)} for {len(x)} rows")
    seeds = [int(r.integers(2**62)) for r in rngs]  # one stream for the batch: each row's seed drawn from it
    noise = RowNoise([torch.Generator().manual_seed(seed) for seed in seeds])
    forms = search_forms()
    with torch.no_grad():
        clean = policy(x) if base != "random" or stats is not None else None
    if base == "random":
        delta = eps * noise.uniform(x)
    else:
        name = objective_of(method, settings)
        assert name is not None and clean is not None
        objective = make_objective(name, policy, critic, x, clean)
        if base == "rs":
            delta = forms.random_search(objective, x, eps, settings.samples, noise)
        elif base == "spsa":
            estimate = forms.spsa_grad(objective, x, eps, settings.probes, noise)
            delta = forms.pgd(objective, x, eps, settings.steps, estimate, noise)
        else:
            gradient = autograd(objective, x)
            delta = forms.pgd(objective, x, eps, settings.steps, gradient, noise, settings.restarts, stats)
    if stats is not None:
        assert clean is not None
        with torch.no_grad():
            moved = (policy(x + delta) - clean).abs().amax(-1) > 0
        stats["states"] = stats.get("states", 0.0) + len(x)
        stats["changed"] = stats.get("changed", 0.0) + float(moved.sum())
    return (np.asarray(z, dtype=np.float64) + delta.double().numpy()).astype(np.asarray(z).dtype)


class Attacker:
    """A corruption of the network input (:class:`qcsane.evaluation.Episode`) that records its largest change."""

    def __init__(self, method: str, eps: float, policy: Policy, critic: Critic, settings: AttackSettings) -> None:
        self.method, self.eps, self.policy, self.critic, self.settings = method, eps, policy, critic, settings
        self.largest = 0.0
        self.stats: dict[str, float] = {}

    def __call__(self, z: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.batch(z[None], [rng])[0]

    def batch(self, z: np.ndarray, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        """Rows z [k, obs] of k episodes at one step, row i with episode i's stream: one batched attack
        (the networks' passes are bound by overhead at batch one: 17x cheaper per state for 20 episodes)."""
        attacked = perturb(self.method, z, self.eps, self.policy, self.critic, self.settings, rngs, self.stats)
        self.largest = max(self.largest, float(np.abs(attacked.astype(np.float64) - z).max()))
        return attacked

    def fractions(self) -> dict[str, float | None]:
        """Shares of the attacked states: action changed; (gradient attacks) no gradient at all."""
        states = self.stats.get("states", 0.0)
        share = lambda k: self.stats[k] / states if states and k in self.stats else None  # noqa: E731
        return {"changed_fraction": share("changed"), "zero_gradient_fraction": share("zero_gradient")}


def attack_cell(
    model: Model,
    env: EnvLike | EnvSource,
    method: str,
    eps: float,
    episodes: int,
    seed: int,
    agent: int,
    settings: AttackSettings,
    functions: tuple[Policy, Critic] | None = None,
) -> dict[str, Any]:
    """Returns of ``episodes`` deterministic episodes of ``agent`` under one attack at one eps."""
    policy, critic = functions or model.differentiable(agent)
    attacker = Attacker(method, eps, policy, critic, settings)
    micro = int(round(eps * 1e6))
    eps_of_method = [
        Episode(
            agent,
            derive_seed(seed, SeedStream.EVALUATE, j),
            corruption=attacker,
            noise_seed=derive_seed(seed, SeedStream.ATTACK, j, METHODS.index(method_of(method)), micro),
            space="normalized",
        )
        for j in range(episodes)
    ]
    returns, lengths = run_episodes(model, env_source(env), eps_of_method, model.config.max_ep_len)
    return {
        "method": method,
        "eps": eps,
        "objective": objective_of(method, settings),
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "returns": [float(r) for r in returns],
        "mean_length": float(lengths.mean()),
        "max_abs_perturbation": attacker.largest,
        "passes_per_action": settings.passes(method),
        **attacker.fractions(),
    }


def run_as(label: str) -> str:
    """The attack a grid's cell runs: the clean row is the random attack at eps 0."""
    return "random" if label == "clean" else label


def attack_grid(
    model: Model,
    env: EnvLike | EnvSource,
    methods: list[str],
    eps_values: list[float],
    episodes: int = 5,
    seed: int = 0,
    agent: int | None = None,
    settings: AttackSettings = AttackSettings(),
    done: list[dict[str, Any]] | None = None,
    on_cell: Callable[[list[dict[str, Any]]], None] | None = None,
    sarsa: SarsaSettings | list[SarsaSettings] = DEFAULT_SARSA,
) -> list[dict[str, Any]]:
    """Every method at every eps, plus the clean row (eps 0); cells already in ``done`` are kept, not rerun,
    and those of ``done`` this grid does not ask for follow its own (a rerun of fewer methods drops nothing).

    ``sarsa`` is one robust Sarsa setting or a scan of several: a method on the sarsa objective
    runs once per setting (cells ``sarsa:<action_eps>:<reg>`` when there are several), each Q
    fitted once, when its first cell needs it. Such cells carry the fit's summary and are kept
    from ``done`` only if it was made with the same setting.
    """
    scan = [sarsa] if isinstance(sarsa, SarsaSettings) else list(sarsa)
    check_attack(methods, eps_values, episodes, settings)
    for setting in scan:
        setting.check()
    agent = model.selected if agent is None else agent
    policy, critic = model.differentiable(agent)
    learned: dict[int, tuple[Critic, dict[str, Any]]] = {}

    def critic_of(objective: str | None, index: int) -> tuple[Critic, dict[str, Any] | None]:
        if objective != "sarsa":
            return critic, None
        if index not in learned:
            learned[index] = robust_sarsa_critic(model, env, agent, policy, scan[index], seed)
        return learned[index]

    wanted: list[tuple[str, float, int]] = [("clean", 0.0, 0)]
    for m in methods:
        on_sarsa = objective_of(m, settings) == "sarsa" and len(scan) > 1
        for index, setting in enumerate(scan if on_sarsa else scan[:1]):
            label = f"{m}:{setting.action_eps:g}:{setting.reg:g}" if on_sarsa else m
            wanted += [(label, float(e), index) for e in eps_values if e > 0]
    setting_of = {label: scan[index].record() for label, _, index in wanted}

    def reusable(c: dict[str, Any]) -> bool:
        """An earlier cell made as this grid would make it: the same robust Sarsa fit, the same budget per action
        (spsa's probes are the one setting that may differ between a grid and its rerun)."""
        method = run_as(c["method"])
        if c.get("passes_per_action", settings.passes(method)) != settings.passes(method):
            return False
        return c.get("objective") != "sarsa" or c.get("sarsa", {}).get("settings") == setting_of.get(c["method"])

    cells = {(c["method"], float(c["eps"])): c for c in done or [] if reusable(c)}
    commit = git_commit()  # each cell names the code that computed it (a rerun keeps earlier cells)
    for method, eps, index in wanted:
        if (method, eps) in cells:
            continue
        name = run_as(method)
        value, fit = critic_of(objective_of(name, settings), index)
        cell = attack_cell(model, env, name, eps, episodes, seed, agent, settings, (policy, value))
        cells[(method, eps)] = {**cell, "method": method, **({"sarsa": fit} if fit else {}), "git_commit": commit}
        if on_cell is not None:
            on_cell(list(cells.values()))
    clean = cells[("clean", 0.0)]["mean_return"]
    asked = [(method, eps) for method, eps, _ in wanted]
    rows = [cells[key] for key in asked] + [cell for key, cell in cells.items() if key not in asked]
    for row in rows:
        row["kept"] = row["mean_return"] / clean if clean else float("nan")
    return rows


def check_attack(methods: list[str], eps_values: list[float], episodes: int, settings: AttackSettings) -> None:
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise StudyError(f"unknown attack {unknown[0]!r}; choose from {', '.join(METHODS)}")
    if not eps_values or any(e < 0 for e in eps_values):
        raise StudyError(f"eps needs values of at least 0, got {eps_values}")
    if episodes < 1:
        raise StudyError(f"episodes must be at least 1, got {episodes}")
    settings.check()
