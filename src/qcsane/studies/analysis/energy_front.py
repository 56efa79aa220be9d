"""The energy-return trade-off of trained spiking actors (``qcsane plot pareto``): one point per measured model,
its energy ratio to the same-size MLP with one weight read per synaptic event and per MAC (``qcsane energy``'s
``totals.ratios_with_memory.mlp_with_neurons``) against the share it keeps of its variant's unregularised
return, and the points no other point beats on both (the Pareto front).

A point is a folder holding ``energy.json`` in a sweep's layout, ``env/variant[/field=value...]/seed<N>``, or a
snapshot's subfolder of one (``seed0/step050000``: an earlier model of a longer run). Its return is its run's
``metrics.csv`` test round at the step the energy was measured on (``energy.json``'s ``steps_trained``), so the
return and the energy are of one model. A point's baseline is the points of its environment and variant at the
preset's settings (the group that is the variant alone, e.g. ``qc-sane`` for ``qc-sane/firing_weight=10.0``),
from any of the folders given: return kept is the point's return over their median.
"""

from __future__ import annotations

import json
import statistics
from dataclasses import dataclass
from pathlib import Path

from qcsane import rundir
from qcsane.errors import StudyError
from qcsane.studies.analysis.aggregate import Run, find_runs

ENERGY = "energy.json"


@dataclass(frozen=True)
class Point:
    """One measured model."""

    path: Path
    """Its energy.json."""
    env: str
    group: str
    """variant[/field=value...], as in a report."""
    seed: int
    step: int
    sops_per_mac: float
    """Synaptic events per action over the same-size MLP's MACs."""
    ratio: float
    """MLP / spiking energy, arithmetic only (neuron updates counted)."""
    ratio_reads: float
    """MLP / spiking energy with one weight read per synaptic event and per MAC."""
    ret: float
    """The run's test return (the chosen metric) at ``step``."""

    @property
    def variant(self) -> str:
        return self.group.split("/")[0]


def _point(energy: Path, runs: dict[Path, Run], metric: str) -> Point:
    folder = energy.parent
    run = next((runs[f] for f in (folder, folder.parent) if f in runs), None)
    if run is None:
        raise StudyError(f"{energy}: no {rundir.METRICS} in its folder or the one above, so no return to pair with it")
    if run.path.name != f"seed{run.seed}":
        raise StudyError(f"{run.path} is not in a sweep's layout (env/variant[/field=value...]/seed<N>)")
    report = json.loads(energy.read_text())
    step = report.get("steps_trained")
    if step is None:
        raise StudyError(f"{energy} does not say which step it measured: run qcsane energy on the model again")
    rows = [r for r in run.rows if int(r["step"]) == int(step)]
    if not rows:
        raise StudyError(f"{run.path / rundir.METRICS} has no test round at step {step}, the step {energy} measured")
    if metric not in rows[0]:
        raise StudyError(f"metric {metric!r} is not a column of {run.path / rundir.METRICS}")
    totals = report["totals"]
    return Point(
        path=energy,
        env=report["env_id"],
        group=run.group,
        seed=run.seed,
        step=int(step),
        sops_per_mac=totals["sops_per_action"] / totals["mlp_macs_per_action"],
        ratio=totals["ratio"],
        ratio_reads=totals["ratios_with_memory"]["mlp_with_neurons"],
        ret=float(rows[-1][metric]),
    )


def find_points(roots: list[str | Path], metric: str, step: int | None = None) -> tuple[list[Point], int]:
    """Every measured model under ``roots`` (with ``step``, those measured at it alone) and how many were left out
    for another step. Refuses a folder with none, and points of more than one environment."""
    points, other_steps = [], 0
    for root in map(Path, roots):
        if not root.is_dir():
            raise StudyError(f"no folder at {root}")
        files = sorted(root.rglob(ENERGY))
        if not files:
            raise StudyError(f"no {ENERGY} under {root}: measure the models with qcsane energy first")
        # the sweep's runs, read as a report reads them (one definition of the layout and the rows)
        runs = {r.path: r for r in find_runs(root)} if any(root.rglob(rundir.METRICS)) else {}
        found = [_point(f, runs, metric) for f in files]
        points += [p for p in found if step is None or p.step == step]
        other_steps += sum(step is not None and p.step != step for p in found)
    if not points:
        raise StudyError(f"no model under {', '.join(map(str, roots))} was measured at step {step}")
    envs = sorted({p.env for p in points})
    if len(envs) > 1:
        raise StudyError(f"one environment per figure; these folders measure {', '.join(envs)}")
    return points, other_steps


def kept(points: list[Point]) -> list[float]:
    """Each point's return over the median return of its variant's baseline points (see the module)."""
    base: dict[str, list[float]] = {}
    for p in points:
        if p.group == p.variant:
            base.setdefault(p.variant, []).append(p.ret)
    missing = sorted({p.variant for p in points} - set(base))
    if missing:
        raise StudyError(
            f"no unregularised run of {', '.join(missing)} to measure the return kept against: add a folder whose "
            f"runs are {' and '.join(missing)} at the preset's settings, measured at the same step"
        )
    medians = {v: statistics.median(r) for v, r in base.items()}
    if any(m <= 0 for m in medians.values()):
        raise StudyError(f"a baseline's median return is not positive ({medians}): a share of it means nothing")
    return [p.ret / medians[p.variant] for p in points]


def front(xs: list[float], ys: list[float]) -> list[bool]:
    """Whether each (x, y) is on the Pareto front (higher is better on both): no other point is at least as good on
    both and better on one."""
    return [
        not any(a >= x and b >= y and (a > x or b > y) for j, (a, b) in enumerate(zip(xs, ys)) if j != i)
        for i, (x, y) in enumerate(zip(xs, ys))
    ]
