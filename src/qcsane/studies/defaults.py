"""The default settings of every study of a run, in one place: the CLI's flags and a sweep spec read them."""

from __future__ import annotations

from typing import Any

EVALUATE: dict[str, Any] = {"episodes": 10, "seed": 0, "model": "best"}
"""``qcsane evaluate`` (and a sweep's ``studies.evaluate``): deterministic episodes of every agent."""

ROBUSTNESS: dict[str, Any] = {
    "sigmas": [1.0, 0.8, 0.6, 0.4, 0.2],
    "seeds": 10,
    "episodes": 5,
    "dims": "all",
    "noise_space": "raw",
    "agent": "selected",
    "model": "best",
}
"""``qcsane robustness`` (Fig. 5): the paper's sigmas, 10 seeds x 5 episodes per (dimension, sigma)."""

ATTACK: dict[str, Any] = {
    "eps": [0.025, 0.05, 0.1],
    "methods": ["random", "mad", "critic", "rs", "spsa", "sarsa"],
    "steps": 10,
    "samples": 16,
    "objective": "mad",
    "restarts": 1,
    "spsa_samples": None,
    "episodes": 5,
    "seed": 0,
    "sarsa_episodes": 10,
    "sarsa_iterations": 2000,
    "sarsa_eps": 0.02,
    "sarsa_reg": 0.1,
    "model": "best",
}
"""``qcsane attack`` (and ``studies.attack``): every attack at three radii in normalised units; robust Sarsa's
Q from 10 clean episodes, 2,000 steps, SA-PPO's regulariser (action ball 0.02 of the bound, weight 0.1)."""

ATTACK_FIELD: dict[str, Any] = {
    **ATTACK,
    "eps": ["0.5x", "standard", "1.5x"],
    "steps": 20,
    "restarts": 4,
    "samples": 80,
    "spsa_samples": 2,
    "episodes": 20,
    "sarsa_eps": [0.02, 0.05],
    "sarsa_reg": [0.1, 1.0],
}
"""``qcsane attack --protocol field``: the SA-DDPG / ATLA protocol. The env's standard radius (HalfCheetah 0.15,
Hopper 0.075, Walker2d 0.05) with half and 1.5 times it; 20 episodes per cell on distinct reset seeds; PGD
with 20 steps and 4 random restarts; random search with 80 candidates (the same 80 objective evaluations
per action as PGD, a gradient counting as one); SPSA with 2 probe pairs per step (2 x 2 x 20 = 80 evaluations,
PGD's budget again); robust Sarsa scanned over 2 x 2 regularisers."""

SHIFT: dict[str, Any] = {
    "mass": [0.5, 0.75, 1.25, 1.5],
    "friction": [0.5, 0.75, 1.25, 1.5],
    "gain": [0.5, 0.75, 1.25, 1.5],
    "action_noise": [0.1, 0.2, 0.3],
    "episodes": 5,
    "seed": 0,
    "model": "best",
}
"""``qcsane shift`` (and ``studies.shift``): each MuJoCo field scaled by 0.5-1.5; Gaussian actuator noise of
0.1-0.3 of the action bound."""

STEP_FACTOR = 2.5
"""Projected signed steps of radius * STEP_FACTOR / steps (the attacks' PGD, robust Sarsa's action search): the
iterate can cross the ball and come back within the steps given."""


# ---------------------------------------------------------------- names the command line offers (no torch here)
STANDARD_EPS = {"HalfCheetah": 0.15, "Hopper": 0.075, "Walker2d": 0.05, "Humanoid": 0.075}
"""The l_inf radius (normalised units) each MuJoCo task is attacked at in SA-PPO / SA-DDPG and ATLA."""
METHODS = ("random", "mad", "critic", "rs", "spsa", "sarsa")  # append only: the index keys the attacker's seed
"""The attacks (:mod:`qcsane.studies.attacks.methods`)."""
OBJECTIVES = ("mad", "critic", "sarsa")
"""What a gradient or search attack maximises."""
GRADIENT_FREE = {"rs", "spsa"}
"""The attacks that never follow the model's gradient."""
SHIFTS = {"mass": ("body_mass", None), "friction": ("geom_friction", None), "gain": ("actuator_gear", 0)}
"""Shift name -> (MuJoCo model field, column or None for the whole field) (:mod:`qcsane.studies.paper.shifts`)."""
ACTION_NOISE = "action_noise"
KINDS = (*SHIFTS, ACTION_NOISE)
"""Every shift a grid takes: the MuJoCo fields, then actuator noise."""
