"""What an attack or a shift grid runs on and where it writes: one object for ``qcsane attack``,
``qcsane shift`` and the sweep's ``studies.attack`` / ``studies.shift``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from qcsane.model import Model


@dataclass(frozen=True)
class Subject:
    """The model, its file, the agent that plays, the folder for NAME.json / NAME.png, and ``context``:
    what the output records of the choice of model (e.g. which snapshot ``--match`` picked)."""

    model: Model
    path: Path
    out: Path
    agent: int
    context: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path, out: Path, agent: int | None = None, context: dict[str, Any] | None = None) -> Subject:
        """Load ``path`` on the CPU; ``agent`` defaults to the model's selected agent."""
        model = Model.load(path, device="cpu")
        return cls(model, Path(path), Path(out), model.agent(agent), dict(context or {}))
