"""One trial of a sweep: train (or resume, or skip), then its studies; and its status.

A trial's directory is a run directory (``qcsane train``'s files) plus ``trial.json``,
which records what is finished: ``trained`` (steps), each study with the settings it ran
with, the attempts, and how the last attempt ended (``status``, ``error``, ``exit``: the
exit code or the signal of a worker that died). Status: ``done`` (trained with the spec's
settings and every study of the spec finished with the spec's settings), ``running`` (a
live process holds the directory's lock), ``failed`` (the last attempt raised or its worker
died; or the directory holds a run trained with other settings than the spec's, which is
refused, naming the fields), ``pending`` (anything else, an interrupted run included: a
rerun resumes it from its checkpoint).

The settings a run trained with (its ``config.json``) are its identity: a spec that differs
from them is refused whether or not training would continue; the only change allowed is a
larger budget that continues exactly (from a checkpoint at an epoch boundary, or one that
ends where the new budget ends). Finished work is never redone or rewritten: a rerun
trains only what is missing and runs only the studies whose result is missing or was made
with other settings.
"""

from __future__ import annotations

import json
import signal
import time
import traceback
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qcsane import rundir
from qcsane.config import Config
from qcsane.errors import QcsaneError, TrainingError
from qcsane.files import atomic_write_json, read_csv
from qcsane.rundir import RunDirLocked, RunLock, describe, lock_state
from qcsane.rundir.layout import CONFIG, METRICS
from qcsane.signals import StopFlag
from qcsane.sweep.spec import Spec, Trial

if TYPE_CHECKING:
    from qcsane.studies.attacks.subject import Subject

STATE = "trial.json"
STATUSES = ("done", "running", "failed", "pending")


class TrialInterrupted(QcsaneError):
    """Training stopped on Ctrl-C; its checkpoint is saved and a rerun resumes it."""


class TrialRefused(TrainingError):
    """The trial's directory holds a run trained with other settings than the spec's."""


def read_state(run_dir: Path) -> dict[str, Any]:
    try:
        return dict(json.loads((run_dir / STATE).read_text()))
    except (OSError, ValueError):
        return {}


def _write(run_dir: Path, state: dict[str, Any]) -> None:
    atomic_write_json(run_dir / STATE, state)


def _normal(config: dict[str, Any]) -> dict[str, Any]:
    """A config mapping with every field (older runs lack the newer ones, which had their defaults)."""
    return Config.from_dict(config).to_dict()


def identity_problem(run_dir: Path, trial: Trial) -> str | None:
    """Why the run in ``run_dir`` cannot be this trial, or None (no run yet, the same, or an exact extension)."""
    info_file = run_dir / CONFIG
    if not info_file.exists():
        return None
    try:
        info = json.loads(info_file.read_text())
        if not isinstance(info, dict) or not {"env", "config"} <= set(info):
            raise ValueError("not a run's config.json (no env and config)")
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise TrainingError(f"{info_file} is unreadable ({type(exc).__name__}: {exc})") from None
    trained = rundir.trained_config(run_dir)  # what trained, if a checkpoint says so: config.json can be edited
    recorded = trained.to_dict() if trained is not None else _normal(info.get("config") or {})
    wanted = _normal(trial.config)
    if info.get("env", {}).get("env_id") not in (None, trial.env):
        return f"trained on {info['env']['env_id']}, the spec says {trial.env}"
    differing = sorted(k for k in wanted if recorded.get(k) != wanted.get(k) and k != "epochs")
    if differing:
        fields = ", ".join(f"{k} (trained {recorded.get(k)!r}, spec {wanted.get(k)!r})" for k in differing)
        return f"trained with other settings: {fields}"
    where = rundir.latest(run_dir)
    step = where.step if where is not None else 0
    spe = int(wanted["steps_per_epoch"])
    if step > trial.total_steps:
        return f"trained {step} steps, more than the spec's budget of {trial.total_steps}"
    tested = _last_test(run_dir)  # test rounds come at epoch ends; an older qcsane also tested at a budget's end
    if tested is not None and tested % spe and tested != trial.total_steps:
        return (  # a longer run would not have tested there
            f"finished a budget of {tested} steps inside an epoch of {spe} steps with a test there (as an older "
            f"qcsane did), which a budget of {trial.total_steps} steps cannot continue exactly"
        )
    return None


def _last_test(run_dir: Path) -> int | None:
    """The step of the run's last test round (metrics.csv's last row), None before its first."""
    metrics = run_dir / METRICS
    if not metrics.exists():
        return None
    rows = read_csv(metrics)
    return int(float(rows[-1]["step"])) if rows else None


def _unreadable(run_dir: Path, exc: BaseException) -> str:
    why = str(exc) if isinstance(exc, QcsaneError) else f"{type(exc).__name__}: {exc}"
    return f"{run_dir} has unreadable files ({why}); repair or move it away, then rerun"


def _identity(run_dir: Path, trial: Trial) -> str | None:
    """:func:`identity_problem` as the message of a failed trial; files it cannot read are one too."""
    try:
        problem = identity_problem(run_dir, trial)
    except (QcsaneError, OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        return _unreadable(run_dir, exc)
    return None if problem is None else f"{run_dir} holds a run {problem}; move it away or change the spec"


def trial_status(spec: Spec, trial: Trial) -> tuple[str, str | None]:
    """(status, detail): the error of a failed trial, the holder of a running one, why a pending one waits.

    A trial whose files cannot be read is failed with the reason: one bad trial never stops a sweep.
    """
    run_dir = spec.out / trial.dir
    state, holder = lock_state(run_dir)
    if state == "live" and holder is not None:
        return "running", describe(holder)
    problem = _identity(run_dir, trial)
    if problem is not None:
        return "failed", problem
    record = read_state(run_dir)
    if _is_done(spec, trial, record):
        return "done", None
    if record.get("status") == "failed":
        return "failed", record.get("error")
    if state == "stale" and holder is not None:
        return "pending", f"stale lock of {describe(holder)}: a rerun takes it over"
    if record.get("status") == "interrupted":
        return "pending", record.get("error")
    return "pending", None


def sweep_status(spec: Spec) -> dict[str, Any]:
    """``{"done": N, "running": N, "failed": N, "pending": N, "trials": [{"dir", "status", "detail", ...}]}``.

    ``error`` is the detail of a failed trial; ``exit`` how the last attempt's worker ended.
    """
    trials = []
    for t in spec.trials():
        status, detail = trial_status(spec, t)
        record = read_state(spec.out / t.dir)
        trials.append(
            {
                "dir": t.dir,
                "status": status,
                "error": detail if status == "failed" else None,
                "detail": detail,
                "attempts": int(record.get("attempts", 0)),
                "exit": record.get("exit"),
            }
        )
    return {**{s: sum(1 for t in trials if t["status"] == s) for s in STATUSES}, "trials": trials}


def _is_done(spec: Spec, trial: Trial, state: dict[str, Any]) -> bool:
    recorded = state.get("config")
    if state.get("trained") != trial.total_steps or recorded is None or _normal(recorded) != _normal(trial.config):
        return False
    done = state.get("studies", {})
    return all(done.get(name) == params for name, params in spec.studies.items())


def record_exit(run_dir: Path, code: int | None, how: str) -> None:
    """Write in ``trial.json`` how a worker that could not say it itself ended (killed by a signal, ...)."""
    with RunLock(run_dir):  # the dead worker's lock was released by the kernel
        state = read_state(run_dir)
        if code is not None and code < 0:
            name = signal.Signals(-code).name if -code in signal.Signals._value2member_map_ else str(-code)
            state["exit"] = {"signal": -code, "name": name}
            error = f"worker process killed by signal {-code} ({name})"
        else:
            state["exit"] = {"code": code}
            error = f"worker process exited with code {code} ({how})"
        state.update(status="failed", error=error, finished=time.time())
        _write(run_dir, state)


def run_trial(spec: Spec, trial: Trial, show_progress: bool = False, stop: StopFlag | None = None) -> dict[str, Any]:
    """Train and study one trial in this process; returns its final state (status done or failed).

    ``stop`` set by another thread or process stops training as Ctrl-C does (checkpoint, then
    :class:`TrialInterrupted`), and keeps a study that has not started from starting.

    Raises :class:`TrialInterrupted` on Ctrl-C (checkpoint saved),
    :class:`~qcsane.rundir.RunDirLocked` when another process holds the directory, and
    :class:`TrialRefused` when it holds a run trained with other settings (recorded as failed).
    """
    run_dir = spec.out / trial.dir
    with RunLock(run_dir) as lock:

        def _write_state(run_dir: Path, state: dict[str, Any]) -> None:  # the lease first: see lock.check
            lock.check()
            _write(run_dir, state)

        state = read_state(run_dir)
        message = _identity(run_dir, trial)
        if message is not None:
            state.update(status="failed", error=message, exit=None)
            _write_state(run_dir, state)
            raise TrialRefused(message)
        if _is_done(spec, trial, state):
            if state.get("status") != "done":
                state.update(status="done", error=None)
                _write_state(run_dir, state)
            return state
        state["attempts"] = int(state.get("attempts", 0)) + 1
        state.update(status="running", started=time.time(), error=None, exit=None)
        _write_state(run_dir, state)
        try:
            if state.get("trained") != trial.total_steps or _normal(state.get("config") or {}) != _normal(trial.config):
                _train(spec, trial, run_dir, show_progress, stop)
                # the settings are recorded once the run trained with them; studies of an older model are void
                state.update(trained=trial.total_steps, config=trial.config, studies={})
                _write_state(run_dir, state)
            studies = state.setdefault("studies", {})
            for name, params in spec.studies.items():
                if studies.get(name) != params:
                    if stop is not None and stop.is_set():
                        raise TrialInterrupted(f"stopped before its {name} study; a rerun runs it")
                    lock.check()
                    STUDIES[name](run_dir, params)
                    studies[name] = params
                    _write_state(run_dir, state)
        except TrialInterrupted as exc:
            state.update(status="interrupted", error=str(exc))
            _write_state(run_dir, state)
            raise
        except RunDirLocked:
            raise
        except BaseException as exc:
            if isinstance(exc, KeyboardInterrupt):
                state.update(status="interrupted", error="interrupted (Ctrl-C); a rerun resumes it")
                _write_state(run_dir, state)
                raise
            state.update(status="failed", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc())
            _write_state(run_dir, state)
            return state
        state.update(status="done", finished=time.time(), error=None, traceback=None)
        _write_state(run_dir, state)
        return state


def _train(spec: Spec, trial: Trial, run_dir: Path, show_progress: bool, stop: StopFlag | None) -> None:
    from qcsane.algorithm import QCSANE

    resume = rundir.latest(run_dir) is not None
    if resume:  # a larger budget (identity_problem allowed it): the run's config.json says so
        info = json.loads((run_dir / CONFIG).read_text())
        if info.get("config", {}).get("epochs") != trial.config["epochs"]:
            atomic_write_json(run_dir / CONFIG, {**info, "config": trial.config})
    model = QCSANE(trial.env, Config.from_dict(trial.config), spec.runtime)
    # no checkpoint yet means no epoch finished: nothing to keep, start afresh
    trainer = model.run(
        trial.total_steps,
        run_dir,
        progress=show_progress,
        resume=resume,
        overwrite=not resume,
        keep=(STATE,),
        snapshots=spec.snapshots,
        stop=stop,
    )
    reached = trainer.t
    if reached < trial.total_steps:
        raise TrialInterrupted(f"interrupted at step {reached}; its checkpoint is saved and a rerun resumes it")


def _evaluate(run_dir: Path, params: dict[str, Any]) -> None:
    from qcsane.evaluation import evaluate_agents
    from qcsane.model import Model

    model = Model.load(run_dir / f"model_{params['model']}.pt", device="cpu")
    returns, lengths = evaluate_agents(model, model.env_id, int(params["episodes"]), int(params["seed"]))
    atomic_write_json(
        run_dir / "evaluate.json",
        {
            "params": params,
            "selected": model.selected,
            "returns": returns.tolist(),
            "lengths": lengths.tolist(),
            "mean": returns.mean(1).tolist(),
            "std": returns.std(1).tolist(),
        },
    )


def _robustness(run_dir: Path, params: dict[str, Any]) -> None:
    from qcsane.studies.paper.robustness import grid_params
    from qcsane.studies.paper.robustness_run import run_robustness

    run_robustness(run_dir, grid_params(**params), workers=1, show_progress=False)


def _subject(run_dir: Path, params: dict[str, Any]) -> Subject:
    """The run's model_{best,last}.pt, its selected agent, results into the run directory."""
    from qcsane.studies.attacks.subject import Subject

    return Subject.load(run_dir / f"model_{params['model']}.pt", run_dir)


def _attack(run_dir: Path, params: dict[str, Any]) -> None:
    from qcsane.studies.attacks.protocol import run_attack

    run_attack(_subject(run_dir, params), params)


def _shift(run_dir: Path, params: dict[str, Any]) -> None:
    from qcsane.studies.paper.shifts import run_shift

    run_shift(_subject(run_dir, params), params)


STUDIES = {"evaluate": _evaluate, "robustness": _robustness, "attack": _attack, "shift": _shift}
