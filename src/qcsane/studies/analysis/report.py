"""``qcsane report SWEEP_DIR``: one Markdown file with a sweep's results, figures beside it.

Sections: test returns per environment and variant (final and best over seeds, the IQM
where there are enough seeds, the probability of improvement over a baseline variant, the
first step reaching a target, the evaluate study), on the held-out test return by default
(``metric``; the published one beside it), the learning curves, the robustness
grids (mean over seeds of each variant's selected-agent heatmap, on one scale per
environment), the sensitivity tables (Tables II and III) where the sweep varies
``quantiles`` or ``n_agents``, and the commands that produced the directory.
"""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from qcsane.errors import StudyError
from qcsane.files import atomic_write_bytes, write_csv
from qcsane.studies.analysis.aggregate import (
    HELDOUT,
    MIN_CI_RUNS,
    MIN_IQM_INTERVAL_RUNS,
    MIN_IQM_RUNS,
    PERMUTATION_STATISTIC,
    PUBLISHED,
    Run,
    as_of,
    curves,
    find_runs,
    first_step_reaching,
    grouped,
    improvement,
    metric_label,
    require_metric,
    sample_std,
    summary,
)
from qcsane.studies.analysis.pairs import pairs_section
from qcsane.studies.analysis.primary import Comparison, primary_section
from qcsane.studies.analysis.reproduce import summary as reproduction
from qcsane.studies.figures.plots import curve_panels, heatmaps
from qcsane.studies.figures.tables import markdown_table
from qcsane.studies.paper.robustness import CLEAN, heatmap_matrix, kept, read_summary
from qcsane.version import __version__

COMMANDS = "commands.log"
"""Each sweep directory's record of the qcsane commands run on it (appended by the CLI)."""


def _pm(s: dict[str, float]) -> str:
    return _mean_std([s["mean"]] * int(s["n"]), s["std"])


def _mean_std(values: Any, std: float | None = None) -> str:
    """mean ± sample std (ddof 1) over seeds; with one seed there is no spread to state."""
    x = np.asarray(values, dtype=float)
    if len(x) < 2:
        return f"{x.mean():.1f} (1 seed)"
    return f"{x.mean():.1f} ± {sample_std(x) if std is None else std:.1f}"


def _with_interval(s: dict[str, Any], key: str) -> str:
    prefix = "iqm" if key == "iqm" else "ci"
    low, high = s[f"{prefix}_low"], s[f"{prefix}_high"]
    if math.isnan(low):
        return f"n/a (n < {MIN_IQM_RUNS if key == 'iqm' else MIN_CI_RUNS})"
    if key == "iqm" and s["iqm_interval"] == "range":  # a 4-run bootstrap interval is the range: say so
        return f"{s[key]:.1f} (range {low:.1f} to {high:.1f})"
    return f"{s[key]:.1f} [{low:.1f}, {high:.1f}]"


def _commits(members: list[Run]) -> tuple[str, list[str]]:
    """The runs' commits, short, most used first ('?' for a run that recorded none)."""
    counts: dict[str, int] = {}
    for m in members:
        for c in m.commits or ("?",):
            counts[c] = counts.get(c, 0) + 1
    ordered = sorted(counts, key=lambda c: -counts[c])
    return ", ".join(f"{c[:7]}" + (f" ({counts[c]})" if len(ordered) > 1 else "") for c in ordered), ordered


def _evaluated(members: list[Run]) -> str:
    files = [m.path / "evaluate.json" for m in members]
    if not all(f.exists() for f in files):
        return "—"
    results = [json.loads(f.read_text()) for f in files]
    per_seed = [r["mean"][r["selected"]] for r in results]
    return f"{_mean_std(per_seed)} ({results[0]['params']['episodes']} ep/seed)"


def _steps_to(members: list[Run], metric: str, target: float) -> str:
    steps = [first_step_reaching(m, metric, target) for m in members]
    return ", ".join("never" if math.isnan(s) else f"{s:.0f}" for s in steps)


def returns_table(
    runs: list[Run],
    metric: str = HELDOUT,
    baseline: str | None = None,
    target: float | None = None,
    final_models: bool = True,
) -> tuple[str, list[dict[str, Any]]]:
    """Markdown and CSV rows of the final and best ``metric`` per (env, variant), over seeds.

    With ``baseline`` (a variant): each variant's probability of improvement over it, P(final
    of a run of the variant > final of a run of the baseline). With ``target``: the first step
    each seed's ``metric`` reached it. The published metric stands beside a held-out one. Without
    ``final_models`` (the runs as of an earlier step) the evaluate column, a study of the final model, says "—".
    """
    require_metric(runs, metric)
    groups = grouped(runs)
    if baseline is not None and not any(group == baseline for _, group in groups):
        raise StudyError(f"baseline {baseline!r} is not a variant of this sweep ({', '.join(g for _, g in groups)})")
    rows, csv_rows = [], []
    for (env, group), members in groups.items():
        finals = [m.rows[-1][metric] for m in members]
        final = summary(finals)
        best = summary([max(r[metric] for r in m.rows) for m in members])
        steps = sorted({int(m.rows[-1]["step"]) for m in members})
        minutes = float(np.mean([m.rows[-1]["time_s"] for m in members])) / 60
        row: list[Any] = [env, group, len(members), "/".join(map(str, steps)), _pm(final)]
        row += [_with_interval(final, "mean"), _with_interval(final, "iqm"), _pm(best)]
        out: dict[str, Any] = {"env": env, "variant": group, "seeds": len(members), "steps": steps[-1]}
        out.update({f"final_{k}": v for k, v in final.items()})
        out.update({f"best_{k}": v for k, v in best.items()})
        if metric != PUBLISHED:
            published = summary([m.rows[-1][PUBLISHED] for m in members])
            row.append(_pm(published))
            out.update({f"published_final_{k}": published[k] for k in ("mean", "std")})
        if baseline is not None:
            text, fields = improvement(finals, [m.rows[-1][metric] for m in groups.get((env, baseline), [])])
            row.append("—" if group == baseline else text)
            out.update(fields)
        if target is not None:
            row.append(_steps_to(members, metric, target))
            out["steps_to_target"] = [first_step_reaching(m, metric, target) for m in members]
        commits, out["commits"] = _commits(members)
        kinds = sorted({m.cpu_kind for m in members})
        out["cpu_kinds"] = kinds
        commits += (
            ""
            if kinds == ["unrecorded"]
            else f"; {len(kinds)} CPU kind{'s' if len(kinds) > 1 else ''}: " + " / ".join(kinds)
        )
        out["reproduced"] = reproduction([m.path for m in members])
        row += [_evaluated(members) if final_models else "—", f"{minutes:.1f}", commits, out["reproduced"]]
        rows.append(row)
        csv_rows.append(out)
    header = ["env", "variant", "n (seeds)", "steps", "final (mean ± sample std)", "final: mean [95% CI]"]
    header += ["final: IQM [95% CI, or the range below 5 seeds]", "best (mean ± sample std)"]
    if metric != PUBLISHED:
        header.append("final published metric (mean ± sample std)")
    if baseline is not None:
        header.append(f"P(final > {baseline}) [95% CI], permutation p (exploratory)")
    if target is not None:
        header.append(f"first step >= {target:g} (per seed)")
    header += ["evaluate: best model (mean ± sample std over seeds)", "minutes/run", "commits (runs); CPU kinds"]
    header.append("reproduced by the code (qcsane reproduce)")
    return markdown_table(header, rows), csv_rows


# ---------------------------------------------------------------------- robustness
def _robustness(run: Run) -> tuple[dict[str, Any], list[dict[str, Any]]] | None:
    meta_file = run.path / "robustness.json"
    if not meta_file.exists():
        return None
    meta = json.loads(meta_file.read_text())
    return meta, [r for r in read_summary(run.path) if r["agent"] == meta["selected"]]


def robustness_section(runs: list[Run], out: Path) -> str:
    """Per environment: the variants' seed-averaged heatmaps on one scale, and a summary table."""
    text = ""
    by_env: dict[str, list[tuple[str, list[Run]]]] = {}
    for (env, group), members in grouped(runs).items():
        by_env.setdefault(env, []).append((group, members))
    for env, groups in by_env.items():
        panels, rows, sigmas, noise_space = [], [], None, "raw"
        for group, members in groups:
            found = [r for r in (_robustness(m) for m in members) if r is not None]
            if len(found) != len(members):
                continue
            params = found[0][0]["params"]
            if any(f[0]["params"] != params for f in found):
                continue  # seeds studied with different grids: not averaged
            sigmas, noise_space = params["sigmas"], params.get("noise_space", "raw")
            dims = heatmap_matrix(found[0][1], sigmas, found[0][0]["selected"])[0]
            matrices = np.stack([heatmap_matrix(f[1], sigmas, f[0]["selected"])[1] for f in found])
            clean = np.array([next(r["mean"] for r in f[1] if r["dim"] == CLEAN) for f in found])
            mean_matrix = matrices.mean(0)
            panels.append((f"{group} (n={len(found)}), clean {clean.mean():.0f}", dims, mean_matrix))
            per_dim = mean_matrix.mean(1)
            noisy = matrices.mean((1, 2))  # per seed: mean over every (dim, sigma) cell
            worst = [dims[i] for i in np.argsort(per_dim)[:3]]
            rows.append(
                [
                    group,
                    len(found),
                    _mean_std(clean),
                    _mean_std(noisy),
                    _percent(kept(noisy, clean)),
                    ", ".join(map(str, worst)),
                    f"{params['seeds']} x {params['episodes']}",
                ]
            )
        if not panels or sigmas is None:
            continue
        name = f"robustness_{_slug(env)}.png"
        per_cell = sorted({str(row[-1]) for row in rows})  # each run's seeds x episodes
        title = f"{env}: selected agents, mean over seeds (n per panel) of {' or '.join(per_cell)} episodes per cell"
        heatmaps(panels, sigmas, out / name, noise_space=noise_space, title=title)
        header = [
            "variant",
            "seeds",
            "clean return",
            "mean return under noise (all cells)",
            "kept (noisy / clean, mean over seeds)",
            "most sensitive dims",
            "episodes per cell",
        ]
        text += f"### {env}\n\n" + markdown_table(header, rows)
        text += f"\nsigmas {', '.join(f'{s:g}' for s in sigmas)}; mean over seeds of the selected agent's mean "
        text += f"return per cell (std over seeds in the table).\n\n![robustness {env}]({name})\n\n"
    return text


def sensitivity_section(runs: list[Run], out: Path) -> str:
    """Tables II/III: for each (env, seed), runs that differ only in quantiles or n_agents."""
    from qcsane.studies.paper.sensitivity import sensitivity

    text = ""
    for field in ("quantiles", "n_agents"):
        sets: dict[tuple[str, int, str], list[Run]] = {}
        for run in runs:
            if f"{field}=" in run.group and (run.path / "robustness.json").exists():
                rest = re.sub(rf"{field}=[^/]*/?", "", run.group).strip("/")
                sets.setdefault((run.env, run.seed, rest), []).append(run)
        for (env, seed, rest), members in sets.items():
            if len(members) < 2:
                continue
            params = json.loads((members[0].path / "robustness.json").read_text())["params"]
            folder = out / f"sensitivity_{_slug(env)}_{field}_seed{seed}"
            folder.mkdir(parents=True, exist_ok=True)
            sensitivity([m.path for m in members], folder, params, field)
            table = (folder / "sensitivity.md").read_text()
            text += f"### {env}, {rest or 'variant'}, seed {seed}: sensitivity to {field}\n\n{table}\n"
            text += f"Files: `{folder.name}/` (sensitivity.md/.tex/.csv, sensitivity_std_heatmap.png).\n\n"
    return text


def _percent(share: float) -> str:
    return "— (clean return <= 0)" if math.isnan(share) else f"{100 * share:.0f}%"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_").lower()


def latest_commands(lines: list[str]) -> list[str]:
    """``commands.log``'s lines (``DATE TIME  qcsane ...``), each command once at its latest run, in the
    order of those runs: a report regenerated ten times lists its command once, with the time that made it."""
    last: dict[str, str] = {}
    for line in filter(str.strip, lines):
        last.pop(command := line.split("  ", 1)[-1].strip(), None)  # re-inserted: ordered by latest run
        last[command] = line.strip()
    return list(last.values())


def build_report(
    sweep_dir: str | Path,
    out: str | Path | None = None,
    command: str | None = None,
    metric: str = HELDOUT,
    baseline: str | None = None,
    target: float | None = None,
    pairs: list[tuple[str, str]] | None = None,
    primary: list[Comparison] | None = None,
    step: int | None = None,
) -> Path:
    """Write ``report.md`` (and its figures and CSVs) for the runs under ``sweep_dir``; returns its path.

    ``metric`` is the column the variants are compared on (default: the held-out test return);
    ``baseline`` and ``target`` add the probability of improvement and the steps to a return
    (:func:`returns_table`); ``pairs`` ((A, B) variants) the seed-by-seed comparisons of
    :mod:`qcsane.studies.analysis.pairs`; ``primary`` the comparisons fixed before the runs, Holm-corrected
    (:mod:`qcsane.studies.analysis.primary`). ``command`` (this report's own command line) is listed after the
    sweep's ``commands.log``. With ``step``, the runs as of that step (:func:`~qcsane.studies.analysis.aggregate.
    as_of`): every final is the test round at ``step``, runs without one are left out and named, and the studies of
    the final models (evaluate, robustness, attacks, shifts, ``:kept`` comparisons) are left out.
    """
    root = Path(sweep_dir)
    runs = find_runs(root)
    scope = ""
    if step is not None:
        if any(c.quantity != "final" for c in primary or []):
            raise StudyError("a :kept comparison is of the final models' attacks: it has no value at --step")
        runs, missing = as_of(runs, step)
        if not runs:
            raise StudyError(f"no run under {root} has a test round at step {step}")
        left = ", ".join(f"{r.path.relative_to(root)} (last step {int(r.rows[-1]['step'])})" for r in missing)
        scope = (
            f"**As of step {step}**: each run's test rounds up to step {step}, so every final below is the round at "
            f"that step; the studies of the final models (evaluate, robustness, attacks, shifts) are left out. "
            + (f"Left out, with no test round at step {step}: {left}.\n" if missing else "Every run is there.\n")
        )
    folder = Path(out) if out is not None else root
    folder.mkdir(parents=True, exist_ok=True)
    table, csv_rows = returns_table(runs, metric, baseline, target, final_models=step is None)
    write_csv(folder / "returns.csv", csv_rows)
    first, first_rows = primary_section(runs, metric, primary) if primary else ("", [])
    if first_rows:
        write_csv(folder / "primary.csv", first_rows)
    paired, paired_rows = pairs_section(runs, metric, pairs) if pairs else ("", [])
    if paired_rows:
        write_csv(folder / "pairs.csv", paired_rows)
    curve_rows = curves(runs, metric)
    write_csv(folder / "curves.csv", curve_rows)
    label = metric_label(metric)
    drawn = curve_panels(curve_rows, folder / "curves.png", label)
    other = (
        f"The published metric ({PUBLISHED}) stands beside it: it is optimistic, the best of n agents' means "
        "on the very episodes that selected it. "
        if metric == HELDOUT
        else ""
    )
    parts = [
        f"# Report: {root.resolve().name}\n",
        f"{len(runs)} runs under `{root}`; qcsane {__version__}; written {time.strftime('%Y-%m-%d %H:%M')}.\n",
        *([scope] if scope else []),
        "## Test returns\n",
        f"Compared on: **{label}** (`{metric}`). {other}"
        "Final: at the end of the last epoch; best: the best epoch; mean ± the sample std (ddof 1) over seeds, the 95% "
        f"percentile-bootstrap interval of the mean (from {MIN_CI_RUNS} seeds) and the interquartile mean "
        f"(from {MIN_IQM_RUNS} seeds; its bootstrap interval from {MIN_IQM_INTERVAL_RUNS}, below that the "
        "range of the runs, which is what a percentile bootstrap of so few runs gives)"
        + (
            f"; P(final > {baseline}): the probability of improvement over {baseline} (pairs of runs), "
            "its bootstrap interval and the exact two-sided permutation p of no difference (statistic: "
            f"{PERMUTATION_STATISTIC}; with 4 runs against 4 the smallest possible p is 0.029); these are "
            "exploratory, uncorrected for multiplicity, unless a comparison is listed under Primary comparisons"
            if baseline
            else ""
        )
        + ". Evaluate: the best model's deterministic episodes after training. Commits: the source "
        "commits the runs trained on (from each run's config.json and last checkpoint); runs of "
        "different commits are comparable only where those commits train alike; CPU kinds: the CPUs, with their vector "
        "units, the runs trained on (config.json's hardware), which a comparison that mixes kinds names: their "
        "kernels round differently, so its runs are not bit for bit what one kind trains; reproduced: the runs "
        "whose first epochs `qcsane reproduce RUN` retrained and compared, at the commit named (bit for bit, or the "
        "largest relative difference of a metric).\n",
        table,
        *(["\n## Primary comparisons\n", first] if first else []),
        *([f"\n## Pairs, seed by seed ({metric})\n", paired] if paired else []),
        "\n## Learning curves\n",
        f"![curves](curves.png)\n\n{label}: {drawn}. Data: `curves.csv`.\n",
    ]
    final_studies = step is None
    robust = robustness_section(runs, folder) if final_studies else ""
    if robust:
        parts += ["## Robustness (Gaussian noise in one state dimension at a time)\n", robust]
    from qcsane.studies.analysis.attack_report import attack_section, shift_section

    attacks = attack_section(runs, folder, baseline) if final_studies else ""
    if attacks:
        parts += ["## Adversarial observations\n", attacks]
    shifts = shift_section(runs) if final_studies else ""
    if shifts:
        parts += ["## Dynamics shifts\n", shifts]
    sens = sensitivity_section(runs, folder)
    if sens:
        parts += ["## Sensitivity\n", sens]
    logged = (root / COMMANDS).read_text().splitlines() if (root / COMMANDS).exists() else []
    commands = "\n".join(latest_commands([*logged, *([command] if command else [])]))
    parts += [
        "## Commands\n",
        "Each command run on this directory once, at its latest run:\n",
        "```\n" + (commands or "(none recorded)") + "\n```\n",
    ]
    path = folder / "report.md"
    atomic_write_bytes(path, "\n".join(parts).encode())
    return path
