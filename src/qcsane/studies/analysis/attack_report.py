"""The report's sections on adversarial observations and dynamics shifts (the runs' ``attack.json``, ``shift.json``).

Per variant, over its seeds: the clean return, and per eps the strongest attack's return
(the lowest over every method; which method, and whether a gradient-free one was
stronger than every gradient one); per shift and factor the mean return. One figure per
environment draws every variant's strongest-attack return against eps on one scale.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from qcsane.rundir.matched import MATCHED
from qcsane.studies.analysis.aggregate import Run, grouped, improvement, sample_std
from qcsane.studies.attacks.methods import GRADIENT_FREE, METHODS, method_of
from qcsane.studies.attacks.protocol import finished, masking
from qcsane.studies.figures.tables import markdown_table
from qcsane.studies.paper.shifts import shift_label

Grids = dict[tuple[str, str], list[dict[str, Any]]]
"""Per (env, variant), the attack grids (``attack.json``) of its runs."""


def _grids(runs: list[Run], name: str) -> tuple[Grids, list[str]]:
    """Per (env, variant), the ``name`` files (attack grids) of its runs that hold a whole grid; variants without
    any left out. Also the files of unfinished grids (:func:`qcsane.studies.attacks.protocol.finished`), left out and
    named: their strongest attack would be that of the cells an interrupted grid reached. :func:`attack_section`
    reads each kind of grid once, here, and hands it to every table."""
    found: Grids = {}
    unfinished: list[str] = []
    for key, members in grouped(runs).items():
        for m in members:
            if (m.path / name).exists():
                result = json.loads((m.path / name).read_text())
                if finished(result):
                    found.setdefault(key, []).append(result)
                else:
                    unfinished.append(f"{m.path / name} ({len(result.get('cells', []))} cells)")
    return found, unfinished


def strongest_by_eps(cells: list[dict[str, Any]]) -> dict[float, dict[str, Any]]:
    """Per eps of a grid's cells, the strongest attack: the lowest mean return over every method there, random
    noise included (``return``, ``method``), and ``masking``: whether a gradient-free attack beat every gradient
    one (None where the grid lacks either kind)."""
    out = {}
    for eps in sorted({c["eps"] for c in cells if c["eps"] > 0}):
        at = [c for c in cells if c["eps"] == eps]
        worst = min(at, key=lambda c: c["mean_return"])
        gradient = min(
            (c["mean_return"] for c in at if method_of(c["method"]) not in GRADIENT_FREE | {"random"}), default=None
        )
        free = min((c["mean_return"] for c in at if method_of(c["method"]) in GRADIENT_FREE), default=None)
        out[eps] = {"return": worst["mean_return"], "method": worst["method"], "masking": None}
        if gradient is not None and free is not None:
            out[eps]["masking"] = free < gradient
    return out


def attack_section(runs: list[Run], folder: Path, baseline: str | None = None) -> str:
    """Markdown for the runs that have an ``attack.json`` ('' if none), and for their matched snapshots; with
    ``baseline`` (a variant), each other variant compared with it seed against seed (:func:`comparison`)."""
    from qcsane.studies.figures.plots import return_lines

    (grids, unfinished), (matched_grids, unfinished_matched) = (
        _grids(runs, "attack.json"),
        _grids(runs, f"{MATCHED}/attack.json"),
    )
    left_out = unfinished + unfinished_matched
    note = (
        "Left out, unfinished (an interrupted grid: the same `qcsane attack` command computes its missing cells): "
        + "; ".join(left_out)
        + ".\n\n"
        if left_out
        else ""
    )
    best, lines, eps_all = _attack_rows(grids)
    if not best:
        return note
    text, xlabel, ylabel = "", "eps (normalised units, l_inf)", "mean return (+- sample std over seeds)"
    for (env, method), points in lines.items():  # the strongest per eps, then one figure per attack
        name = f"attack_{env.lower().replace('-', '_')}" + ("" if method == STRONGEST else f"_{method}")
        title = f"{env}: " + ("strongest attack per eps" if method == STRONGEST else f"the {method} attack")
        return_lines(points, "variant", "eps", xlabel, title, folder / f"{name}.png", ylabel)
        text += f"![{title}]({name}.png)\n\n"
    header = ["env", "variant", "seeds", "commits", "clean return (median)"] + [
        f"eps {e:g}: strongest, median model (mean; kept; method; masking)" for e in eps_all
    ]
    intro = (
        "The strongest attack per eps: the lowest mean return over every method the run has (random, mad, critic, "
        "sarsa and each setting of a robust Sarsa scan, rs, spsa) of each seed's model; the median over seeds (the "
        "median model, SA-DDPG's convention), the mean beside it; kept = the median / the median clean return; "
        "'gradient-free stronger' counts the seeds where a gradient-free attack beat every gradient attack (a sign "
        "of gradient masking); commits: the code that computed the cells (each cell's git_commit). Settings in "
        "each run's attack.json.\n\n"
    )
    out = intro + note + markdown_table(header, best) + "\n" + text + masking_section(grids)
    if baseline is not None:
        out += comparison(grids, baseline)
    matched, _, eps_matched = _attack_rows(matched_grids, with_step=True)
    if matched:
        header = ["env", "variant", "seeds", "commits", "target", "snapshot steps", "clean return"] + [
            f"eps {e:g}: strongest (kept; method; masking)" for e in eps_matched
        ]
        out += (
            "### At matched quality\n\nEach run's snapshot whose held-out return was nearest the target "
            f"(`qcsane attack RUN --match RETURN`, in `RUN/{MATCHED}/`), attacked as above.\n\n"
            + markdown_table(header, matched)
            + "\n"
        )
        if baseline is not None:
            out += comparison(matched_grids, baseline, "at matched quality")
    return out


def comparison(grids: Grids, baseline: str, where: str = "") -> str:
    """Per variant and eps, against ``baseline``: P(the strongest attack's return on a seed's model > on a
    baseline seed's) and P(the share of its own clean return kept > the baseline's), over every pair of seeds,
    each with its interval and exact permutation p ('' when the baseline has no grid)."""
    per: dict[tuple[str, str], tuple[list[dict[float, dict[str, Any]]], np.ndarray]] = {}
    for (env, group), results in grids.items():
        per[(env, group)] = ([strongest_by_eps(r["cells"]) for r in results], _clean(results))
    rows = []
    for (env, group), (strongest, clean) in per.items():
        if group == baseline or (env, baseline) not in per:
            continue
        base, base_clean = per[(env, baseline)]
        for eps in sorted(set.intersection(*(set(s) for s in strongest + base))):
            x, y = (np.array([s[eps]["return"] for s in runs_of]) for runs_of in (strongest, base))
            kept = "— (a clean return <= 0)"
            if (clean > 0).all() and (base_clean > 0).all():
                kept = improvement(x / clean, y / base_clean)[0]
            rows.append([env, group, f"{len(x)} x {len(y)}", f"{eps:g}", improvement(x, y)[0], kept])
    if not rows:
        return ""
    header = ["env", "variant", f"seeds (variant x {baseline})", "eps"]
    header += [f"P(strongest-attack return > {baseline}) [95% CI], p", f"P(kept > {baseline}) [95% CI], p"]
    return (
        f"### Against {baseline}{', ' + where if where else ''}\n\nPer seed's model: the strongest attack's return, "
        "and the share of its own clean return it keeps; P over every pair of a variant's seed and one of "
        f"{baseline}'s, its bootstrap interval (from 3 seeds each) and exact permutation p. The return says "
        "which attacked policy does more; kept, which loses less of its own.\n\n" + markdown_table(header, rows) + "\n"
    )


STRONGEST = "strongest"


def _attack_rows(
    loaded: Grids, with_step: bool = False
) -> tuple[list[list[Any]], dict[tuple[str, str], list[dict[str, Any]]], list[float]]:
    """Per (env, variant), the table row of its grids; per (env, attack or 'strongest'), every
    variant's points (mean and std over seeds); the eps that every run has (the columns)."""
    strongest = {k: [strongest_by_eps(r["cells"]) for r in results] for k, results in loaded.items()}
    every = [set(s) for per_run in strongest.values() for s in per_run]
    eps_all = sorted(set.intersection(*every)) if every else []
    rows: list[list[Any]] = []
    lines: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for (env, group), results in loaded.items():
        clean = _clean(results)
        row: list[Any] = [env, group, len(results), cell_commits(results)]
        if with_step:
            matched = [r.get("matched", {}) for r in results]
            row.append(", ".join(sorted({f"{m['target']:g}" for m in matched if "target" in m})))
            row.append(", ".join(str(m.get("step")) for m in matched))
        row.append(f"{np.median(clean):.1f}")
        have = [{(c["method"], c["eps"]) for c in r["cells"]} for r in results]
        for method in (m for m in METHODS if all((m, e) in h for h in have for e in eps_all)):
            points = lines.setdefault((env, method), [])
            points.append({"variant": group, "eps": 0.0, "mean_return": clean.mean(), "std_return": sample_std(clean)})
            for eps in eps_all:
                at = np.array([_cell(r, method, eps)["mean_return"] for r in results])
                points.append({"variant": group, "eps": eps, "mean_return": at.mean(), "std_return": sample_std(at)})
        points = lines.setdefault((env, STRONGEST), [])
        points.append({"variant": group, "eps": 0.0, "mean_return": clean.mean(), "std_return": sample_std(clean)})
        for eps in eps_all:
            values = np.array([s[eps]["return"] for s in strongest[(env, group)]])
            methods = ", ".join(sorted({s[eps]["method"] for s in strongest[(env, group)]}))
            masked = sum(bool(s[eps]["masking"]) for s in strongest[(env, group)])
            kept = np.median(values) / np.median(clean) if np.median(clean) > 0 else float("nan")
            row.append(
                f"{np.median(values):.1f} ({values.mean():.1f}; {100 * kept:.0f}%; {methods}; "
                f"gradient-free stronger: {masked}/{len(results)})"
            )
            points.append(
                {"variant": group, "eps": eps, "mean_return": values.mean(), "std_return": sample_std(values)}
            )
        rows.append(row)
    return rows, dict(sorted(lines.items(), key=lambda kv: (kv[0][0], kv[0][1] != STRONGEST))), eps_all


def cell_commits(results: list[dict[str, Any]]) -> str:
    """The commits (short) that computed a study's cells; 'unrecorded' for cells from before cells named theirs."""
    found = {str(c["git_commit"])[:7] if c.get("git_commit") else "unrecorded" for r in results for c in r["cells"]}
    return ", ".join(sorted(found))


def masking_section(grids: Grids) -> str:
    """Per variant and eps, the gradient-masking check of :func:`qcsane.studies.attacks.protocol.masking`
    over the seeds ('' when no run's grid recorded it)."""
    rows = []
    for (env, group), results in grids.items():
        checks = [masking(r["cells"]) for r in results]
        for eps in sorted({c["eps"] for check in checks for c in check}):
            at = [c for check in checks for c in check if c["eps"] == eps]
            if all(c["zero_gradient_fraction"] is None for c in at):
                continue  # grids made before the check existed

            def share(key: str, cells: list[dict[str, Any]] = at) -> str:
                values = [c[key] for c in cells if c[key] is not None]
                return f"{100 * np.mean(values):.0f}%" if values else "—"

            stronger = [c["gradient_free_stronger"] for c in at if c["gradient_free_stronger"] is not None]
            rs_wins = [c["rs_beats_pgd"] for c in at if c.get("rs_beats_pgd") is not None]
            rs_on = ", ".join(sorted({c["rs_objective"] for c in at if c.get("rs_beats_pgd") is not None}))
            budgets = ", ".join(str(b) for b in sorted({c["gradient_budget"] for c in at}))
            rows.append(
                [env, group, len(at), f"{eps:g}", share("zero_gradient_fraction"), share("changed_fraction_mad")]
                + [share("changed_fraction_rs"), budgets, f"{sum(stronger)}/{len(stronger)}"]
                + [f"{sum(rs_wins)}/{len(rs_wins)}" + (f" ({rs_on})" if rs_on else "")]
            )
    if not rows:
        return ""
    header = ["env", "variant", "seeds", "eps", "no gradient (states)", "action changed: mad", "action changed: rs"]
    header += ["gradient budget (evaluations/action)", "gradient-free stronger at no larger budget (seeds)"]
    header += ["rs beats PGD on its objective (seeds)"]
    return (
        "### Gradient masking\n\nMean over seeds: the share of attacked states where every gradient of the "
        "gradient attacks was exactly zero (the largest over mad, critic, sarsa), the share whose action mad and rs "
        "changed, the seeds where a gradient-free attack with no larger budget beat every gradient attack, and "
        "the seeds where random search beat the gradient attack on the same objective (named) at no larger "
        "budget: a sign that the gradient misleads, even where another attack is stronger still.\n\n"
        + markdown_table(header, rows)
        + "\n"
    )


def _clean(results: list[dict[str, Any]]) -> np.ndarray:
    """Each grid's clean return (its cell of method 'clean')."""
    return np.array([clean_return(r) for r in results])


def clean_return(result: dict[str, Any]) -> float:
    """A grid's clean return (its cell of method 'clean')."""
    return float(_cell(result, "clean", 0.0)["mean_return"])


def _cell(result: dict[str, Any], method: str, eps: float) -> dict[str, Any]:
    return next(c for c in result["cells"] if c["method"] == method and c["eps"] == eps)


def shift_section(runs: list[Run]) -> str:
    """Markdown for the runs that have a ``shift.json`` ('' if none)."""
    found = {k: [r for r in v if (r.path / "shift.json").exists()] for k, v in grouped(runs).items()}
    found = {k: v for k, v in found.items() if v}
    if not found:
        return ""
    results = {key: [json.loads((m.path / "shift.json").read_text()) for m in v] for key, v in found.items()}
    everywhere = [[(c["shift"], c["factor"]) for c in r["cells"]] for rs in results.values() for r in rs]
    keys = [k for k in everywhere[0] if all(k in cells for cells in everywhere)]  # cells every run has
    rows = []
    for (env, group), runs_of in results.items():
        means = [
            np.mean([next(c["mean_return"] for c in r["cells"] if (c["shift"], c["factor"]) == k) for r in runs_of])
            for k in keys
        ]
        rows.append([env, group, len(runs_of), cell_commits(runs_of), *(f"{m:.1f}" for m in means)])
    header = ["env", "variant", "seeds", "commits", *(shift_label(s, f) for s, f in keys)]
    return (
        "Mean return over seeds with one MuJoCo field scaled for whole episodes (restored after each), or "
        "Gaussian actuator noise (std / action bound); the cells every run has; commits: the code that computed "
        "the cells.\n\n" + markdown_table(header, rows) + "\n"
    )
