"""Dynamics shifts: the trained policy on a MuJoCo model whose masses, frictions or actuator gains are scaled.

As robust-RL evaluations since RARL (Pinto et al. 2017) report them: every body's mass
(``mass``: ``model.body_mass``), every geom's friction coefficients (``friction``:
``model.geom_friction``, sliding, torsional and rolling) or every actuator's gear
(``gain``: ``model.actuator_gear[:, 0]``, the force per unit of control) multiplied by a
factor, through MuJoCo's own model fields, for the length of one episode; the fields are
restored when the episode ends (also on an error). A factor of 1 changes nothing.

And actuator noise (``action_noise``, any environment): Gaussian noise of standard deviation
``std * act_limit`` added to every action, clipped to the bound
(:attr:`qcsane.evaluation.Episode.action_noise`); its "factor" is the std, 0 changes nothing.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import gymnasium as gym
import numpy as np

from qcsane.envs import EnvLike, EnvSource, env_source
from qcsane.errors import StudyError
from qcsane.evaluation import Episode, run_episodes
from qcsane.files import atomic_write_json, earlier_cells, file_sha256, git_commit
from qcsane.model import Model
from qcsane.seeds import SeedStream, derive_seed
from qcsane.studies.attacks.subject import Subject
from qcsane.studies.defaults import ACTION_NOISE, KINDS, SHIFTS
from qcsane.studies.figures.tables import count


def mujoco_model(env: gym.Env, env_id: str = "") -> Any:
    """The MuJoCo model under ``env``'s wrappers, or a one-line refusal."""
    model = getattr(env.unwrapped, "model", None)
    if model is None or type(model).__name__ != "MjModel":
        raise StudyError(f"a dynamics shift needs a MuJoCo environment; {env_id or env} has no MuJoCo model")
    return model


def shift_label(name: str, factor: float) -> str:
    """How a cell is named in tables: 'clean', 'mass x0.5', 'action noise 0.1'."""
    if name == "clean":
        return name
    return f"action noise {factor:g}" if name == ACTION_NOISE else f"{name} x{factor:g}"


@contextlib.contextmanager
def shifted(env: gym.Env, name: str, factor: float) -> Iterator[gym.Env]:
    """``env`` with one field of its MuJoCo model scaled by ``factor``, restored on exit."""
    if name not in SHIFTS:
        raise StudyError(f"unknown shift {name!r}; choose from {', '.join(SHIFTS)}")
    if factor <= 0:
        raise StudyError(f"a shift factor must be positive, got {factor}")
    field, column = SHIFTS[name]
    values = getattr(mujoco_model(env), field)
    saved = values.copy()
    try:
        if column is None:
            values *= factor
        else:
            values[:, column] *= factor
        yield env
    finally:
        values[...] = saved


def shift_cell(
    model: Model, env: EnvLike | EnvSource, name: str, factor: float, episodes: int, seed: int, agent: int
) -> dict[str, Any]:
    """Returns of ``episodes`` deterministic episodes of ``agent`` with one shift applied to every episode."""
    source = env_source(env)
    envs = [source.test_env(model.config.max_ep_len) for _ in range(episodes)]
    noise = factor if name == ACTION_NOISE else 0.0
    micro = int(round(noise * 1e6))
    try:
        with contextlib.ExitStack() as stack:
            if name != ACTION_NOISE:
                for e in envs:
                    stack.enter_context(shifted(e, name, factor))
            runs = [
                Episode(
                    agent,
                    derive_seed(seed, SeedStream.EVALUATE, j),
                    noise_seed=derive_seed(seed, SeedStream.ACTION_NOISE, j, micro),
                    action_noise=noise,
                )
                for j in range(episodes)
            ]
            returns, lengths = run_episodes(model, source, runs, model.config.max_ep_len, envs=envs)
    finally:
        for e in envs:
            e.close()
    return {
        "shift": name,
        "factor": factor,
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "returns": [float(r) for r in returns],
        "mean_length": float(lengths.mean()),
    }


def shift_grid(
    model: Model,
    env: EnvLike | EnvSource,
    shifts: dict[str, list[float]],
    episodes: int = 5,
    seed: int = 0,
    agent: int | None = None,
    done: list[dict[str, Any]] | None = None,
    on_cell: Callable[[list[dict[str, Any]]], None] | None = None,
) -> list[dict[str, Any]]:
    """The clean row (every factor 1, no noise) and every shift at every factor; ``kept`` = return / clean return.

    Cells already in ``done`` (same model, agent, episodes and seed) are kept, not rerun; ``on_cell`` sees the
    cells so far after each new one."""
    if episodes < 1:
        raise StudyError("episodes must be at least 1")
    if not shifts:
        raise StudyError("give at least one shift (mass, friction, gain or action_noise factors)")
    agent = model.selected if agent is None else agent
    for name, factors in shifts.items():
        if name not in KINDS:
            raise StudyError(f"unknown shift {name!r}; choose from {', '.join(KINDS)}")
        if name == ACTION_NOISE and (not factors or any(f < 0 for f in factors)):
            raise StudyError(f"action_noise needs standard deviations of at least 0, got {factors}")
        if name != ACTION_NOISE and (not factors or any(f <= 0 for f in factors)):
            raise StudyError(f"{name} needs positive factors, got {factors}")
    if any(name in SHIFTS for name in shifts):
        probe = env_source(env).test_env(model.config.max_ep_len)
        try:
            mujoco_model(probe, model.env_id)
        finally:
            probe.close()
    cells = {(c["shift"], float(c["factor"])): c for c in done or []}
    wanted = [("clean", 1.0)] + [(n, float(f)) for n, fs in shifts.items() for f in fs]
    commit = git_commit()  # each cell names the code that computed it (a rerun keeps earlier cells)
    for name, factor in wanted:
        if (name, factor) in cells:
            continue
        if name == "clean":
            cell = shift_cell(model, env, ACTION_NOISE, 0.0, episodes, seed, agent) | {"shift": "clean", "factor": 1.0}
        else:
            cell = shift_cell(model, env, name, factor, episodes, seed, agent)
        cells[(name, factor)] = {**cell, "git_commit": commit}
        if on_cell is not None:
            on_cell(list(cells.values()))
    rows = [cells[key] for key in wanted]
    clean = rows[0]["mean_return"]
    for row in rows:
        row["kept"] = row["mean_return"] / clean if clean else float(np.nan)
    return rows


def run_shift(subject: Subject, params: dict[str, Any]) -> dict:
    """``qcsane shift`` and the sweep's ``studies.shift``: the grid into ``subject.out``'s ``shift.json`` and
    ``shift.png`` (``subject.context`` written beside). The file is rewritten after every cell;
    a rerun on the same model file (by its SHA-256), agent, episodes and seed computes only the missing cells."""
    from qcsane.studies.figures.plots import return_lines

    model, model_path, agent = subject.model, subject.path, subject.agent
    shifts = {name: [float(f) for f in params[name]] for name in KINDS if params.get(name)}
    episodes, seed = int(params["episodes"]), int(params["seed"])
    digest = file_sha256(model_path)
    result = {"model": str(model_path), "model_sha256": digest, "env_id": model.env_id, "agent": agent}
    result |= {"params": params, **subject.context}
    path = subject.out / "shift.json"

    def same(previous: dict[str, Any]) -> bool:  # the model's content, never its path: retrained in place differs
        identity = [
            previous.get("model_sha256"),
            previous.get("agent"),
            *(previous["params"].get(k) for k in ("episodes", "seed")),
        ]
        return identity == [digest, agent, episodes, seed]

    done = earlier_cells(path, same)

    def save(cells: list[dict[str, Any]]) -> None:
        atomic_write_json(path, {**result, "cells": cells})

    rows = shift_grid(model, model.env_id, shifts, episodes, seed, agent, done, save)
    result["cells"] = rows
    atomic_write_json(path, result)
    title = f"{model.env_id}, agent {agent}: dynamics shifts, {count(episodes, 'episode')} per point"
    fields = [name for name in shifts if name in SHIFTS]
    xlabel = "; ".join(
        ([f"{', '.join(fields)}: factor x nominal"] if fields else [])
        + (["action noise: std / action bound"] if ACTION_NOISE in shifts else [])
    )
    neutral = {name: (0.0 if name == ACTION_NOISE else 1.0) for name in shifts}
    ylabel = f"mean return (+- std over {count(episodes, 'episode')})"
    return_lines(rows, "shift", "factor", xlabel, title, subject.out / "shift.png", ylabel, neutral)
    return result
