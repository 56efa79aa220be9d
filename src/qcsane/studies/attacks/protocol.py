"""The attack study of one model: its settings, the field's protocol, the strongest attack and the masking check.

:mod:`qcsane.studies.attacks.methods` holds the attacks themselves; this module runs a grid of them on
a :class:`~qcsane.studies.attacks.subject.Subject` (``qcsane attack`` and the sweep's
``studies.attack``) and says what the grid shows:

* **eps** in normalised units, numbers or relative to the environment's standard radius:
  ``standard`` is :data:`STANDARD_EPS`'s value for the env (the radii of SA-PPO's and ATLA's
  MuJoCo configs: HalfCheetah 0.15, Hopper 0.075, Walker2d 0.05, Humanoid 0.075), ``0.5x`` half of it;
* **robust Sarsa scanned**: ``sarsa_eps`` and ``sarsa_reg`` may be lists; every pair is
  fitted and attacked (its authors' advice: keep the strongest), each fit with its
  convergence check (:func:`qcsane.studies.attacks.robust_sarsa.robust_sarsa_critic`);
* **strongest**: per eps, the lowest mean return over every attack of the grid, and per
  objective the stronger of its gradient and gradient-free attacks (:func:`strongest`);
* **gradient masking** (:func:`masking`): per eps, the share of attacked states where the
  gradient attacks had no gradient at all, the share whose action they changed against random
  search's, and whether a gradient-free attack with no larger budget beat every gradient attack.

Cells of an earlier result are reused only when the model file's SHA-256 and every setting
match (never on the model's path: a model retrained in place is another model).
"""

from __future__ import annotations

import itertools
from dataclasses import asdict
from typing import Any

from qcsane.errors import StudyError
from qcsane.files import atomic_write_json, earlier_cells, file_sha256
from qcsane.studies.attacks.methods import (
    GRADIENT_FREE,
    OBJECTIVES,
    AttackSettings,
    attack_grid,
    check_attack,
    method_of,
)
from qcsane.studies.attacks.robust_sarsa import SarsaSettings
from qcsane.studies.attacks.subject import Subject
from qcsane.studies.defaults import STANDARD_EPS
from qcsane.studies.figures.tables import count


def standard_eps(env_id: str) -> float:
    """The field's radius for ``env_id`` (``HalfCheetah-v5`` -> 0.15); an error for other environments."""
    family = env_id.split(":")[-1].split("-")[0]
    if family not in STANDARD_EPS:
        known = ", ".join(f"{k} {v:g}" for k, v in STANDARD_EPS.items())
        raise StudyError(f"eps 'standard' has no value for {env_id} (known: {known}); give eps as numbers")
    return STANDARD_EPS[family]


def resolve_eps(values: list[Any], env_id: str | None) -> list[float]:
    """Numbers as they are; ``standard`` and ``<k>x`` (k times it) from :func:`standard_eps`.

    With ``env_id`` None (a spec checked before any env is known) relative values are only parsed.
    """
    out: list[float] = []
    for value in values:
        if isinstance(value, bool):
            raise StudyError(f"eps must be numbers, 'standard' or '<k>x', got {value!r}")
        if isinstance(value, (int, float)):
            out.append(float(value))
            continue
        text = str(value).strip()
        factor_text = "1" if text == "standard" else text[:-1] if text.endswith("x") else None
        try:
            factor = float(factor_text) if factor_text is not None else float(text)
        except ValueError:
            raise StudyError(f"eps must be numbers, 'standard' or '<k>x' (e.g. 0.5x), got {value!r}") from None
        if factor_text is None:
            out.append(factor)
        else:
            out.append(factor * (standard_eps(env_id) if env_id is not None else 1.0))
    return out


def sarsa_scan(params: dict[str, Any]) -> list[SarsaSettings]:
    """Every (sarsa_eps, sarsa_reg) pair of the study's settings, each a number or a list."""

    def values(key: str) -> list[Any]:
        given = params.get(key)
        return list(given) if isinstance(given, (list, tuple)) else [given]

    scan = [
        SarsaSettings.from_params({**params, "sarsa_eps": e, "sarsa_reg": r})
        for e, r in itertools.product(values("sarsa_eps"), values("sarsa_reg"))
    ]
    if not scan:
        raise StudyError("sarsa_eps and sarsa_reg need at least one value each")
    return scan


def settings_of(params: dict[str, Any]) -> AttackSettings:
    probes = params.get("spsa_samples")
    return AttackSettings(
        int(params["steps"]),
        int(params["samples"]),
        str(params["objective"]),
        int(params.get("restarts", 1)),
        None if probes is None else int(probes),
    )


def strongest(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per objective and eps, the stronger of its gradient attack and its gradient-free ones (the lower return);
    and per eps (objective ``any``) the strongest of every attack of the grid."""
    out = []
    for objective in (*OBJECTIVES, "any"):
        for eps in sorted({r["eps"] for r in rows if r["eps"] > 0}):
            same = [r for r in rows if r["eps"] == eps and (objective == "any" or r["objective"] == objective)]
            if not same:
                continue
            worst = min(same, key=lambda r: r["mean_return"])
            gradient = [r for r in same if method_of(r["method"]) not in GRADIENT_FREE | {"random"}]
            free = [r for r in same if method_of(r["method"]) in GRADIENT_FREE]
            out.append(
                {
                    "objective": objective,
                    "eps": eps,
                    "method": worst["method"],
                    "mean_return": worst["mean_return"],
                    "kept": worst.get("kept"),
                    "gradient_return": min((r["mean_return"] for r in gradient), default=None),
                    "gradient_free_return": min((r["mean_return"] for r in free), default=None),
                }
            )
    return out


def masking(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per eps, the signs of gradient masking in a grid.

    ``zero_gradient_fraction``: of the states the gradient attacks (mad, critic, sarsa) attacked,
    the share where every gradient they computed was exactly zero (the largest over them);
    ``changed_fraction``: the share whose action mad changed, beside rs's; ``gradient_free_stronger``:
    a gradient-free attack whose budget (objective evaluations per action) is no larger than the
    gradient attacks' beat every gradient attack; ``rs_beats_pgd``: random search beat the gradient
    attack on its own objective (``rs_objective``: mad, critic or sarsa, the lowest of a robust Sarsa
    scan) at no larger budget, whatever the other attacks did.
    """
    out = []
    for eps in sorted({r["eps"] for r in rows if r["eps"] > 0}):
        at = [r for r in rows if r["eps"] == eps]
        gradient = [r for r in at if method_of(r["method"]) not in GRADIENT_FREE | {"random"}]
        budget = max((r.get("passes_per_action", 0) for r in gradient), default=0)
        free = [r for r in at if method_of(r["method"]) in GRADIENT_FREE and r.get("passes_per_action", 0) <= budget]
        zero = [r["zero_gradient_fraction"] for r in gradient if r.get("zero_gradient_fraction") is not None]

        def changed(method: str, cells: list[dict[str, Any]] = at) -> float | None:
            return next((r.get("changed_fraction") for r in cells if r["method"] == method), None)

        best_gradient = min((r["mean_return"] for r in gradient), default=None)
        best_free = min((r["mean_return"] for r in free), default=None)
        rs = next((r for r in free if r["method"] == "rs"), None)
        same = [r for r in gradient if rs is not None and method_of(r["method"]) == rs.get("objective")]
        pgd = min((r["mean_return"] for r in same), default=None)
        out.append(
            {
                "eps": eps,
                "zero_gradient_fraction": max(zero) if zero else None,
                "changed_fraction_mad": changed("mad"),
                "changed_fraction_rs": changed("rs"),
                "gradient_budget": budget,
                "gradient_return": best_gradient,
                "gradient_free_return": best_free,
                "gradient_free_stronger": (
                    None if best_gradient is None or best_free is None else bool(best_free < best_gradient)
                ),
                "rs_objective": None if rs is None else rs.get("objective"),
                "rs_beats_pgd": None if rs is None or pgd is None else bool(rs["mean_return"] < pgd),
            }
        )
    return out


def finished(result: dict[str, Any]) -> bool:
    """Whether an ``attack.json`` holds a whole grid: :func:`run_attack` writes ``strongest`` (and ``masking``)
    only after the last cell; the file an interrupted grid leaves has its settings and cells alone, and its
    strongest attack would be that of the cells it reached."""
    return "strongest" in result


def settings_record(settings: AttackSettings, episodes: int, seed: int, agent: int) -> dict[str, Any]:
    """What makes two attack grids comparable cell by cell (a rerun reuses cells only when it matches)."""
    return {**asdict(settings), "episodes": episodes, "seed": seed, "agent": agent, "units": "normalised, l_inf"}


CELL_SETTINGS = ("spsa_samples",)
"""Settings of one method's cells alone: grids that differ only in these share their other cells (the grid
keeps a cell only at the budget per action the rerun would give it, :func:`qcsane.studies.attacks.methods.attack_grid`).
A grid recorded before a setting existed matches a rerun whatever its value."""


def comparable(previous: dict[str, Any] | None, record: dict[str, Any]) -> bool:
    """Whether an earlier grid's recorded settings let a rerun with ``record`` reuse its cells."""
    if not isinstance(previous, dict):
        return False
    strip = lambda r: {k: v for k, v in r.items() if k not in CELL_SETTINGS}  # noqa: E731
    return strip(previous) == strip(record)


def run_attack(subject: Subject, params: dict[str, Any]) -> dict:
    """``qcsane attack`` and the sweep's ``studies.attack``: the grid into ``subject.out``'s ``attack.json``
    and ``attack.png``.

    ``params`` are :data:`qcsane.studies.defaults.ATTACK`'s keys (the ``sarsa_`` ones and
    ``restarts`` may be absent: their defaults). The file is rewritten after every cell, so an
    interrupted grid keeps what it computed; a rerun on the same model file (by its SHA-256) with
    the same settings computes only the missing cells. ``subject.context`` is written beside.
    """
    from qcsane.studies.figures.plots import return_lines

    model, agent, context = subject.model, subject.agent, subject.context
    settings = settings_of(params)
    eps = resolve_eps(list(params["eps"]), model.env_id)
    methods, episodes, seed = list(params["methods"]), int(params["episodes"]), int(params["seed"])
    check_attack(methods, eps, episodes, settings)
    scan = sarsa_scan(params)
    record = {
        "model_sha256": file_sha256(subject.path),
        "env_id": model.env_id,
        **settings_record(settings, episodes, seed, agent),
    }
    path = subject.out / "attack.json"
    done = earlier_cells(path, lambda previous: comparable(previous.get("settings"), record))
    head = {"model": str(subject.path), "settings": record, **context}

    def save(cells: list[dict[str, Any]]) -> None:
        atomic_write_json(path, {**head, "cells": cells})

    rows = attack_grid(model, model.env_id, methods, eps, episodes, seed, agent, settings, done, save, scan)
    result = {**head, "cells": rows, "strongest": strongest(rows), "masking": masking(rows)}
    atomic_write_json(path, result)
    title = f"{model.env_id}, agent {agent}: attacks (l_inf, normalised units), {count(episodes, 'episode')} per point"
    ylabel = f"mean return (+- std over {count(episodes, 'episode')})"
    return_lines(rows, "method", "eps", "eps (normalised units)", title, subject.out / "attack.png", ylabel)
    return result
