"""What a robustness grid (:mod:`qcsane.studies.paper.robustness`) is drawn as: the paper's table of
"(mean, std)" cells and the Fig. 5 heatmap, one panel per agent; its presentation."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from qcsane.files import atomic_write_bytes
from qcsane.studies.figures.plots import heatmaps
from qcsane.studies.figures.tables import count, markdown_table, mean_std
from qcsane.studies.paper.robustness import CLEAN, heatmap_matrix


def robustness_table(summary: list[dict[str, Any]], sigmas: Sequence[float], agent: int) -> str:
    """The paper's layout: one row per dimension, one '(mean, std)' cell per sigma."""
    cells = {(r["dim"], r["sigma"]): r for r in summary if r["agent"] == agent}
    rows: list[list[Any]] = []
    clean = cells.get((CLEAN, 0.0))
    if clean:
        rows.append(["clean", *(mean_std(clean["mean"], clean["std"]) for _ in sigmas)])
    for d in sorted({k[0] for k in cells if k[0] != CLEAN}):
        rows.append([d, *(mean_std(cells[(d, s)]["mean"], cells[(d, s)]["std"]) for s in sigmas)])
    return markdown_table(["dim", *(f"sigma={s:g}" for s in sigmas)], rows)


def write_figures(
    out: Path, env_id: str, selected: int, members: list[int], summary: list[dict[str, Any]], params: dict[str, Any]
) -> None:
    """``robustness_heatmap.png`` and ``robustness_table.md`` of a grid's summary, one panel / table per agent."""
    sigmas = params["sigmas"]
    clean = {r["agent"]: r["mean"] for r in summary if r["dim"] == CLEAN}
    panels = [
        (
            f"{env_id} agent {m}" + (" (selected)" if m == selected else "") + f", clean {clean[m]:.0f}",
            *heatmap_matrix(summary, sigmas, m),
        )
        for m in members
    ]
    title = f"{env_id}: return with Gaussian noise on one state dimension"
    title += f" ({count(params['seeds'], 'seed')} x {count(params['episodes'], 'episode')} per cell)"
    heatmaps(panels, sigmas, out / "robustness_heatmap.png", noise_space=params["noise_space"], title=title)
    table = "".join(
        f"### agent {m}\n\n" * (len(members) > 1) + robustness_table(summary, sigmas, m) + "\n" for m in members
    )
    atomic_write_bytes(out / "robustness_table.md", table.encode())
