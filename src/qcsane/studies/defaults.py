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
