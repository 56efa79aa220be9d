"""Tables II and III: sensitivity of the robustness grid to the number of quantiles c or of agents n."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from qcsane.config import Config
from qcsane.errors import StudyError
from qcsane.files import atomic_write_bytes, write_csv
from qcsane.rundir.layout import CONFIG
from qcsane.studies.figures.plots import heatmaps
from qcsane.studies.figures.tables import latex_table, markdown_table, mean_std
from qcsane.studies.paper.robustness import CLEAN
from qcsane.studies.paper.robustness_run import cached_or_run


def run_configs(runs: list[str | Path]) -> list[dict[str, Any]]:
    """Each run's config.json (config normalised to the current fields); refuses mixed environments."""
    infos = []
    for run in runs:
        f = Path(run) / CONFIG
        if not f.exists():
            raise StudyError(f"{run} is not a run directory (no config.json)")
        info = json.loads(f.read_text())
        info["config"] = Config.from_dict(info["config"]).to_dict()  # older runs stored runtime fields too
        infos.append(info)
    envs = {i["env"]["env_id"] for i in infos}
    if len(envs) > 1:
        raise StudyError(f"runs are on different environments: {', '.join(sorted(envs))}")
    return infos


def varied_field(infos: list[dict[str, Any]], named: str | None) -> str:
    """The one Config field the runs differ in; refuses any other difference by name."""
    keys = set().union(*(i["config"] for i in infos))
    differing = sorted(k for k in keys if len({json.dumps(i["config"].get(k)) for i in infos}) > 1)
    allowed = [named] if named else ["quantiles", "n_agents"]
    extra = [k for k in differing if k not in allowed]
    if extra:
        raise StudyError(
            f"runs differ in {', '.join(extra)} besides {' or '.join(allowed)}; "
            "a sensitivity study varies one parameter"
        )
    if len(differing) != 1:
        raise StudyError(
            f"runs must differ in exactly one of {', '.join(allowed)}; they differ in "
            f"{', '.join(differing) or 'nothing'}"
        )
    return differing[0]


def sensitivity(
    runs: list[str | Path], out: Path, params: dict[str, Any], parameter: str | None = None, workers: int | None = None
) -> str:
    """Per (dim, sigma), mean and std across runs of the mean return; writes .md, .tex, .csv and a heatmap.

    Returns the varied field.
    """
    if len(runs) < 2:
        raise StudyError("sensitivity needs at least two runs")
    infos = run_configs(runs)
    field = varied_field(infos, parameter)
    # grids not in the runs (other settings, or another model) go into out/grids/, never into a run
    summaries = [cached_or_run(r, params, workers, out / "grids" / f"{i}_{Path(r).name}") for i, r in enumerate(runs)]
    sigmas = params["sigmas"]
    labels = [str(i["config"][field]) for i in infos]
    rows, means, stds = [], {}, {}
    for d in sorted({r["dim"] for r in summaries[0] if r["dim"] != CLEAN}):
        for s in sigmas:
            vals = [next(r["mean"] for r in summ if r["dim"] == d and r["sigma"] == s) for summ in summaries]
            means[(d, s)], stds[(d, s)] = float(np.mean(vals)), float(np.std(vals))
            rows.append(
                {
                    "dim": d,
                    "sigma": s,
                    "mean": means[(d, s)],
                    "std": stds[(d, s)],
                    **{f"{field}={lab}": v for lab, v in zip(labels, vals)},
                }
            )
    write_csv(out / "sensitivity.csv", rows)
    dims = sorted({d for d, _ in means})
    cells = [[d, *(mean_std(means[(d, s)], stds[(d, s)]) for s in sigmas)] for d in dims]
    header = ["dim", *(f"sigma={s:g}" for s in sigmas)]
    md = f"Sensitivity to {field} over {', '.join(labels)}: (mean, std) across runs\n\n" + markdown_table(header, cells)
    atomic_write_bytes(out / "sensitivity.md", md.encode())
    tex = latex_table(["dim", *(f"$\\sigma={s:g}$" for s in sigmas)], cells)
    atomic_write_bytes(out / "sensitivity.tex", tex.encode())
    std_matrix = np.array([[stds[(d, s)] for s in sigmas] for d in dims])
    heatmaps(
        [(f"std across {field}", dims, std_matrix)],
        sigmas,
        out / "sensitivity_std_heatmap.png",
        colorbar_label="std of mean return",
        cmap="magma",
    )
    return field
