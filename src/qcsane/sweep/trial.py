"""One trial of a sweep: train (or resume, or skip), then its studies; and its status.

A trial's directory is a run directory (``qcsane train``'s files) plus ``trial.json``,
which records what is finished: ``trained`` (steps), each study with the settings it ran
with, and the last error. Status: ``done`` (trained and every study of the spec finished
with the spec's settings), ``running`` (a live process holds the directory's lock),
``failed`` (the last attempt raised; its error is kept), ``pending`` (anything else,
including a run interrupted mid-training: a rerun resumes it from its checkpoint).
Finished work is never redone or rewritten: a rerun trains only what is missing and runs
only the studies whose result is missing or was made with other settings.
"""

from __future__ import annotations

import json
import os
import time
import traceback
from pathlib import Path
from typing import Any

from qcsane.errors import QcsaneError, TrainingError
from qcsane.files import atomic_write_json
from qcsane.sweep.spec import Spec, Trial
from qcsane.train.lock import RunDirLocked, RunLock, holder_of

STATE = "trial.json"
STATUSES = ("done", "running", "failed", "pending")
FAIL_ENV = "QCSANE_SWEEP_FAIL"
"""Test hook: a trial whose directory contains this variable's value raises (attempts counted in trial.json)."""


class TrialInterrupted(QcsaneError):
    """Training stopped on Ctrl-C; its checkpoint is saved and a rerun resumes it."""


def read_state(run_dir: Path) -> dict[str, Any]:
    try:
        return dict(json.loads((run_dir / STATE).read_text()))
    except (OSError, ValueError):
        return {}


def _write_state(run_dir: Path, state: dict[str, Any]) -> None:
    atomic_write_json(run_dir / STATE, state)


def trial_status(spec: Spec, trial: Trial) -> tuple[str, str | None]:
    """(status, detail): detail is the error of a failed trial, the holder of a running one."""
    run_dir = spec.out / trial.dir
    holder = holder_of(run_dir)
    if holder is not None:
        return "running", f"pid {holder.get('pid')} on {holder.get('host')}"
    state = read_state(run_dir)
    if _is_done(spec, trial, state):
        return "done", None
    if state.get("status") == "failed":
        return "failed", state.get("error")
    return "pending", None


def sweep_status(spec: Spec) -> dict[str, Any]:
    """``{"done": N, "running": N, "failed": N, "pending": N, "trials": [{"dir", "status", "error"}]}``."""
    trials = []
    for t in spec.trials():
        status, detail = trial_status(spec, t)
        trials.append({"dir": t.dir, "status": status, "error": detail if status == "failed" else None})
    return {**{s: sum(1 for t in trials if t["status"] == s) for s in STATUSES}, "trials": trials}


def _is_done(spec: Spec, trial: Trial, state: dict[str, Any]) -> bool:
    if state.get("trained") != trial.total_steps or state.get("config") != trial.config:
        return False
    done = state.get("studies", {})
    return all(done.get(name) == params for name, params in spec.studies.items())


def run_trial(spec: Spec, trial: Trial, show_progress: bool = False) -> dict[str, Any]:
    """Train and study one trial in this process; returns its final state (status done or failed).

    Raises :class:`TrialInterrupted` on Ctrl-C (checkpoint saved) and
    :class:`~qcsane.train.lock.RunDirLocked` when another process holds the directory.
    """
    run_dir = spec.out / trial.dir
    with RunLock(run_dir):
        state = read_state(run_dir)
        if _is_done(spec, trial, state):
            return state
        state["attempts"] = int(state.get("attempts", 0)) + 1
        state.update(status="running", config=trial.config, started=time.time(), error=None)
        _write_state(run_dir, state)
        try:
            if os.environ.get(FAIL_ENV) and os.environ[FAIL_ENV] in trial.dir:
                raise RuntimeError(f"injected failure ({FAIL_ENV}={os.environ[FAIL_ENV]})")
            if state.get("trained") != trial.total_steps:
                _train(spec, trial, run_dir, show_progress)
                state.update(trained=trial.total_steps, studies={})  # studies of an older model are void
                _write_state(run_dir, state)
            studies = state.setdefault("studies", {})
            for name, params in spec.studies.items():
                if studies.get(name) != params:
                    STUDIES[name](run_dir, params)
                    studies[name] = params
                    _write_state(run_dir, state)
        except TrialInterrupted:
            state.update(status="pending", error=None)
            _write_state(run_dir, state)
            raise
        except RunDirLocked:
            raise
        except BaseException as exc:
            state.update(status="failed", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
            _write_state(run_dir, state)
            if isinstance(exc, KeyboardInterrupt):
                raise
            return state
        state.update(status="done", finished=time.time(), error=None, traceback=None)
        _write_state(run_dir, state)
        return state


def _train(spec: Spec, trial: Trial, run_dir: Path, show_progress: bool) -> None:
    from qcsane.api import QCSANE
    from qcsane.config import Config
    from qcsane.train import Trainer

    info_file = run_dir / "config.json"
    resume = (run_dir / "checkpoint.json").exists()
    if resume:
        info = json.loads(info_file.read_text()) if info_file.exists() else {}
        recorded = info.get("config") or {}
        if recorded != trial.config:
            _extend(run_dir, trial, info)
    agent = QCSANE(trial.env, Config.from_dict(trial.config), spec.runtime)
    # no checkpoint yet means no epoch finished: nothing to keep, start afresh
    trainer = Trainer(
        agent,
        agent.env_source,
        run_dir=run_dir,
        progress=show_progress,
        resume=resume,
        overwrite=not resume,
        keep=(STATE,),
        snapshots=spec.snapshots,
    )
    trainer.run(trial.total_steps)
    if trainer.t < trial.total_steps:
        raise TrialInterrupted(f"{trial.dir} interrupted at step {trainer.t}; its checkpoint is saved")


def _extend(run_dir: Path, trial: Trial, info: dict[str, Any]) -> None:
    """A larger budget for a trained trial (only ``epochs`` differs): it continues from its checkpoint.

    Exact (the rows equal those of a run with the larger budget from the start) when the
    old budget ended at an epoch boundary, which is required.
    """
    recorded = info.get("config") or {}
    differing = sorted(k for k in set(recorded) | set(trial.config) if recorded.get(k) != trial.config.get(k))
    step = int(json.loads((run_dir / "checkpoint.json").read_text())["step"])
    spe = int(trial.config["steps_per_epoch"])
    if differing != ["epochs"] or step > trial.total_steps or step % spe:
        why = (
            f"differs in {', '.join(differing)}"
            if differing != ["epochs"]
            else f"stopped at step {step}, which a budget of {trial.total_steps} steps cannot continue exactly"
        )
        raise TrainingError(f"{run_dir} holds a run that {why}; move it away or change the spec")
    atomic_write_json(run_dir / "config.json", {**info, "config": trial.config})


def _evaluate(run_dir: Path, params: dict[str, Any]) -> None:
    from qcsane.evaluation import evaluate_agents
    from qcsane.model import Model

    agent = Model.load(run_dir / f"model_{params['model']}.pt", device="cpu")
    returns, lengths = evaluate_agents(agent, agent.env_id, int(params["episodes"]), int(params["seed"]))
    atomic_write_json(
        run_dir / "evaluate.json",
        {
            "params": params,
            "selected": agent.selected,
            "returns": returns.tolist(),
            "lengths": lengths.tolist(),
            "mean": returns.mean(1).tolist(),
            "std": returns.std(1).tolist(),
        },
    )


def _robustness(run_dir: Path, params: dict[str, Any]) -> None:
    from qcsane.studies.robustness import grid_params, run_robustness

    run_robustness(run_dir, grid_params(**params), workers=1, show_progress=False)


STUDIES = {"evaluate": _evaluate, "robustness": _robustness}
