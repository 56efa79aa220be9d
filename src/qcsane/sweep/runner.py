"""Running a sweep: the trials not yet done, on worker processes here (``local``) or through Ray Tune.

Both backends run the same function, :func:`qcsane.sweep.trial.run_trial`, in a process
of its own per attempt (a crash or a leaked thread cannot touch the other trials); a
failed attempt is retried up to ``retries`` times, then reported while the others go on.
A trial another process holds is reported as running and left alone.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from qcsane.errors import QcsaneError
from qcsane.sweep.spec import Spec, Trial
from qcsane.sweep.trial import TrialInterrupted, read_state, run_trial, trial_status
from qcsane.train.lock import RunDirLocked

BACKENDS = ("local", "ray")


@dataclass
class Outcome:
    """What happened to one trial in this invocation."""

    trial: Trial
    status: str
    """done | failed | running (held by another process) | pending (interrupted)."""
    attempts: int = 0
    error: str | None = None


def _child(spec: Spec, trial: Trial) -> None:
    """One attempt in a fresh process: exit 0 done, 3 failed, 4 interrupted, 5 held elsewhere."""
    # Its own process group: a Ctrl-C at the terminal reaches the sweep alone, which passes one
    # SIGINT on (a second one would abort the trainer mid-step instead of checkpointing).
    os.setpgrp()
    import torch

    torch.set_num_threads(int(spec.resources["cpus"]))
    try:
        state = run_trial(spec, trial)
    except TrialInterrupted:
        os._exit(4)
    except RunDirLocked:
        os._exit(5)
    except KeyboardInterrupt:
        os._exit(4)
    os._exit(0 if state.get("status") == "done" else 3)


def run_local(
    spec: Spec,
    trials: list[Trial],
    workers: int,
    report: Callable[[Outcome], None] = lambda o: None,
) -> list[Outcome]:
    """Run ``trials`` on up to ``workers`` processes at a time; Ctrl-C stops them (checkpoints saved)."""
    ctx = mp.get_context("spawn")  # a fresh interpreter per attempt: no torch state shared
    queue = [(t, 1) for t in trials]
    live: dict[Any, tuple[Trial, int]] = {}
    outcomes: dict[str, Outcome] = {}
    try:
        while queue or live:
            while queue and len(live) < workers:
                trial, attempt = queue.pop(0)
                proc = ctx.Process(target=_child, args=(spec, trial), name=f"qcsane-trial:{trial.dir}")
                _start(proc, int(spec.resources["cpus"]))
                live[proc] = (trial, attempt)
            time.sleep(0.2)
            for proc in [p for p in live if not p.is_alive()]:
                trial, attempt = live.pop(proc)
                proc.join()
                outcome = _outcome(spec, trial, attempt, proc.exitcode)
                if outcome.status == "failed" and attempt <= spec.retries:
                    queue.append((trial, attempt + 1))
                    continue
                outcomes[trial.dir] = outcome
                report(outcome)
    except KeyboardInterrupt:
        for proc in live:  # each worker checkpoints and exits after its current step
            if proc.pid is not None and proc.is_alive():
                os.kill(proc.pid, signal.SIGINT)
        for proc, (trial, attempt) in live.items():
            proc.join(timeout=120)
            outcomes[trial.dir] = Outcome(trial, "pending", attempt, "interrupted; a rerun resumes it")
        raise
    return [outcomes[t.dir] for t in trials]


def _start(proc: Any, threads: int) -> None:
    """Start a worker whose OpenMP/BLAS pools (read at its imports) have ``threads`` threads."""
    names = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
    saved = {k: os.environ.get(k) for k in names}
    for k in names:
        os.environ.setdefault(k, str(threads))
    try:
        proc.start()
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _outcome(spec: Spec, trial: Trial, attempt: int, code: int | None) -> Outcome:
    state = read_state(spec.out / trial.dir)
    if code == 0:
        return Outcome(trial, "done", attempt)
    if code == 5:
        return Outcome(trial, "running", attempt, trial_status(spec, trial)[1])
    if code == 4:
        return Outcome(trial, "pending", attempt, "interrupted; a rerun resumes it")
    error = state.get("error") if code == 3 else f"worker process exited with code {code}"
    return Outcome(trial, "failed", attempt, error or f"worker process exited with code {code}")


# ---------------------------------------------------------------------- Ray Tune
def _ray_trainable(spec: Spec, trials: dict[str, Trial]) -> Callable[[dict[str, Any]], None]:
    def trainable(config: dict[str, Any]) -> None:
        import torch
        from ray import tune

        torch.set_num_threads(int(spec.resources["cpus"]))
        trial = trials[config["trial"]]
        state = run_trial(spec, trial)
        if state.get("status") != "done":
            raise RuntimeError(state.get("error") or "trial failed")  # Ray retries it (FailureConfig)
        tune.report({"trained": state.get("trained", 0), "attempts": state.get("attempts", 1)})

    return trainable


def run_ray(spec: Spec, trials: list[Trial], workers: int | None, address: str | None) -> list[Outcome]:
    """Run ``trials`` as one Ray Tune grid; joins the cluster at ``address`` or starts Ray on 127.0.0.1."""
    if not address or address.rsplit(":", 1)[0] in ("127.0.0.1", "localhost", "[::1]"):
        # A Ray instance of our own (or one on loopback) serves this machine only: every server on
        # 127.0.0.1 (Ray maps 127.0.0.1 to the node's address unless told this is no cluster),
        # no usage statistics.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
        from ray import tune
    except ImportError as exc:
        raise QcsaneError('the ray backend needs Ray Tune: pip install "qcsane[ray]"') from exc
    started = False
    if not ray.is_initialized():
        if address:
            try:
                ray.init(address=address, log_to_driver=False)
            except ConnectionError as exc:
                raise QcsaneError(
                    f"cannot join the Ray cluster at {address}: {exc}. A cluster started with `ray start` "
                    "uses token authentication: set RAY_AUTH_MODE=token here, with the cluster's token in "
                    "~/.ray/auth_token or RAY_AUTH_TOKEN"
                ) from exc
        else:
            ray.init(
                _node_ip_address="127.0.0.1",
                include_dashboard=False,
                num_cpus=workers or os.cpu_count(),
                log_to_driver=False,
            )
        started = True
    try:
        resources = {"cpu": spec.resources["cpus"], "gpu": spec.resources["gpus"]}
        trainable = tune.with_resources(_ray_trainable(spec, {t.dir: t for t in trials}), resources)
        tuner = tune.Tuner(
            trainable,
            param_space={"trial": tune.grid_search([t.dir for t in trials])},
            tune_config=tune.TuneConfig(max_concurrent_trials=workers or 0),
            run_config=tune.RunConfig(
                name="ray",
                storage_path=str((spec.out / "_ray").resolve()),
                failure_config=tune.FailureConfig(max_failures=spec.retries),
                verbose=0,
            ),
        )
        tuner.fit()
    finally:
        if started:
            ray.shutdown()
    outcomes = []
    for t in trials:
        status, detail = trial_status(spec, t)
        attempts = int(read_state(spec.out / t.dir).get("attempts", 0))
        outcomes.append(Outcome(t, status, attempts, detail))
    return outcomes


def run_sweep(
    spec: Spec,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    report: Callable[[Outcome], None] = lambda o: None,
) -> list[Outcome]:
    """Run every trial that is not done; done trials are skipped, running ones reported and left alone."""
    if backend not in BACKENDS:
        raise QcsaneError(f"backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if workers is not None and workers < 1:
        raise QcsaneError("--workers must be at least 1")
    spec.out.mkdir(parents=True, exist_ok=True)
    skipped, todo = [], []
    for t in spec.trials():
        status, detail = trial_status(spec, t)
        if status in ("done", "running"):
            skipped.append(Outcome(t, status, 0, detail))
        else:
            todo.append(t)
    for o in skipped:
        report(o)
    if not todo:
        ran: list[Outcome] = []
    elif backend == "local":
        cores = os.cpu_count() or 1
        default = max(1, cores // int(spec.resources["cpus"]))
        ran = run_local(spec, todo, workers or default, report)
    else:
        ran = run_ray(spec, todo, workers, address)
        for o in ran:
            report(o)
    by_dir = {o.trial.dir: o for o in skipped + ran}
    return [by_dir[t.dir] for t in spec.trials()]
