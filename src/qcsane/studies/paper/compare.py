"""``qcsane compare``: the robustness grids of several runs side by side (Fig. 5 panels), on one colour scale."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from qcsane.errors import StudyError
from qcsane.files import atomic_write_bytes
from qcsane.studies.figures.plots import heatmaps
from qcsane.studies.figures.tables import count, markdown_table
from qcsane.studies.paper.robustness import CLEAN, heatmap_matrix, kept
from qcsane.studies.paper.robustness_run import cached_or_run
from qcsane.studies.paper.sensitivity import run_configs


def compare(
    runs: list[str | Path],
    out: Path,
    params: dict[str, Any],
    labels: list[str] | None = None,
    workers: int | None = None,
) -> None:
    """The selected agents' heatmaps on one colour scale, and which run keeps the largest share of its return.

    Returns are those of the robustness grid itself: its clean episodes and every noisy cell
    start from reset seeds of their own stream, which no agent was selected on (held out by
    construction). Per dimension the table gives each run's mean return under noise (over the
    sigmas) and the share of its clean return kept (:func:`qcsane.studies.paper.robustness.kept`,
    as ``qcsane report``); "keeps most" names the run with the largest share.
    """
    infos = run_configs(runs)  # same environment, real run directories
    env_id = infos[0]["env"]["env_id"]
    names = labels or [Path(r).name for r in runs]
    if len(names) != len(runs):
        raise StudyError("labels: one label per run, got another count")
    # grids not in the runs (other settings, or another model) go into out/grids/, never into a run
    summaries = [cached_or_run(r, params, workers, out / "grids" / f"{i}_{Path(r).name}") for i, r in enumerate(runs)]
    sigmas = params["sigmas"]
    panels, cleans = [], []
    for name, summ in zip(names, summaries):
        sel = next(r["agent"] for r in summ)
        clean = next(r["mean"] for r in summ if r["agent"] == sel and r["dim"] == CLEAN)
        cleans.append(clean)
        panels.append((f"{name}, clean {clean:.0f}", *heatmap_matrix(summ, sigmas, sel)))
    title = f"{env_id}: selected agent of each run (clean and noisy episodes on held-out reset seeds)"
    title += f"; {count(params['seeds'], 'seed')} x {count(params['episodes'], 'episode')} per cell"
    heatmaps(panels, sigmas, out / "compare_heatmap.png", noise_space=params["noise_space"], title=title)
    rows: list[list[Any]] = [["clean", *(f"{c:.1f}" for c in cleans), "—"]]
    for i, d in enumerate(panels[0][1]):
        noisy = [float(p[2][i].mean()) for p in panels]
        shares = [kept(v, c) for v, c in zip(noisy, cleans)]
        cells = [f"{v:.1f} ({'n/a' if np.isnan(k) else f'{100 * k:.0f}%'})" for v, k in zip(noisy, shares)]
        best = "— (a clean return <= 0)" if any(np.isnan(shares)) else names[int(np.argmax(shares))]
        rows.append([d, *cells, best])
    text = (
        f"{env_id}: mean return under noise over sigmas {', '.join(f'{s:g}' for s in sigmas)} "
        f"({params['noise_space']} units) per dimension, and in brackets the share of the run's clean return "
        "kept (noisy / clean); keeps most: the largest share.\n\n"
    )
    table = markdown_table(["dim", *names, "keeps most (share of clean)"], rows)
    atomic_write_bytes(out / "compare_table.md", (text + table).encode())
