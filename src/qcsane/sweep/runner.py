"""Running a sweep: the trials not yet done, on worker processes here (``local``) or through Ray Tune.

Both backends run the same function, :func:`qcsane.sweep.trial.run_trial`, in a process
of its own per attempt (a crash or a leaked thread cannot touch the other trials); a
failed attempt is retried up to ``retries`` times, then reported while the others go on.
A trial another process holds is reported as running and left alone.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from qcsane.errors import ConfigError, QcsaneError, Terminated
from qcsane.files import atomic_write_json
from qcsane.rundir.lock import HEARTBEAT_S, RunDirLocked, lease_timeout
from qcsane.signals import StopFlag, on_sigterm
from qcsane.sweep.spec import Spec, SpecError, Trial
from qcsane.sweep.trial import TrialInterrupted, TrialRefused, read_state, record_exit, run_trial, trial_status

BACKENDS = ("local", "ray")


@dataclass
class Outcome:
    """What happened to one trial in this invocation."""

    trial: Trial
    status: str
    """done | failed | running (held by another process) | interrupted (a rerun resumes it) | pending."""
    attempts: int = 0
    error: str | None = None


EXIT_DONE, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_LOCKED, EXIT_REFUSED = 0, 3, 4, 5, 6
"""How a worker says how its attempt ended; any other exit (a signal, a crash) is recorded by the sweep."""


def _child(spec: Spec, trial: Trial, stop: StopFlag, environ: dict[str, str]) -> None:
    """One attempt in a fresh process; its exit status says how it ended (EXIT_*).

    ``environ`` is the sweep's environment when it started the attempt: a process forked from
    the server has the server's, which may be older.

    ``stop`` (an Event the sweep sets before it sends SIGINT) is checked between training steps
    and before each study: a SIGINT that arrives before any handler is installed, while SIGINT
    is still ignored as the sweep's own was (``cmd &``), is not lost.
    """
    # Its own process group: a Ctrl-C at the terminal reaches the sweep alone, which passes one
    # SIGINT on (a second one would abort the trainer mid-step instead of checkpointing).
    os.setpgrp()
    os.environ.clear()
    os.environ.update(environ)
    signal.signal(signal.SIGINT, signal.default_int_handler)  # KeyboardInterrupt in the studies too
    import torch

    torch.set_num_threads(int(spec.resources["cpus"]))
    try:
        state = run_trial(spec, trial, stop=stop)
    except (TrialInterrupted, KeyboardInterrupt):
        os._exit(EXIT_INTERRUPTED)
    except RunDirLocked:
        os._exit(EXIT_LOCKED)
    except TrialRefused:
        os._exit(EXIT_REFUSED)
    os._exit(EXIT_DONE if state.get("status") == "done" else EXIT_FAILED)


def run_local(
    spec: Spec,
    trials: list[Trial],
    workers: int,
    report: Callable[[Outcome], None] = lambda o: None,
) -> list[Outcome]:
    """Run ``trials`` on up to ``workers`` processes at a time; Ctrl-C or SIGTERM stops them (checkpoints saved)."""
    with on_sigterm():  # each worker checkpoints, then the sweep exits
        return _run_local(spec, trials, workers, report)


def _run_local(spec: Spec, trials: list[Trial], workers: int, report: Callable[[Outcome], None]) -> list[Outcome]:
    ctx = _context()
    queue = [(t, 1) for t in trials]
    live: dict[Any, tuple[Trial, int]] = {}
    stop = ctx.Event()
    outcomes: dict[str, Outcome] = {}
    try:
        while queue or live:
            while queue and len(live) < workers:
                trial, attempt = queue.pop(0)
                environ = _environ(int(spec.resources["cpus"]))
                proc = ctx.Process(target=_child, args=(spec, trial, stop, environ), name=f"qcsane-trial:{trial.dir}")
                _start(proc, environ)
                live[proc] = (trial, attempt)
            time.sleep(0.2)
            for proc in [p for p in live if not p.is_alive()]:
                trial, attempt = live.pop(proc)
                proc.join()
                outcome = _outcome(spec, trial, attempt, proc.exitcode)
                if outcome.status == "failed" and attempt <= spec.retries and proc.exitcode != EXIT_REFUSED:
                    queue.append((trial, attempt + 1))
                    continue
                outcomes[trial.dir] = outcome
                report(outcome)
    except KeyboardInterrupt:
        stop.set()
        for proc in live:  # each worker checkpoints and exits after its current step
            if proc.pid is not None and proc.is_alive():
                os.kill(proc.pid, signal.SIGINT)
        for proc, (trial, attempt) in live.items():
            _end(proc, grace=STOP_GRACE_S)
            if proc.exitcode not in (EXIT_INTERRUPTED, EXIT_DONE, EXIT_FAILED):
                record_exit(spec.out / trial.dir, proc.exitcode, "stopped by Ctrl-C of the sweep")
            outcomes[trial.dir] = Outcome(trial, "interrupted", attempt, "interrupted; a rerun resumes it")
        raise
    return [outcomes[t.dir] for t in trials]


STOP_GRACE_S = 120.0
"""How long a stopped sweep waits for a worker to checkpoint before it terminates it."""


def _end(proc: Any, grace: float) -> None:
    """Wait ``grace`` seconds for a stopped worker, then SIGTERM (a trainer still checkpoints on it), then
    SIGKILL: the sweep never exits leaving a worker behind (nor waits for one at its exit)."""
    proc.join(timeout=grace)
    for escalate in (proc.terminate, proc.kill):
        if not proc.is_alive():
            return
        escalate()
        proc.join(timeout=30)


PRELOAD = ("torch", "gymnasium", "qcsane.algorithm", "qcsane.sweep.trial")
"""What the server that forks the workers imports once, so that no attempt imports it again (about
2 s each on this project's machines, docs/speed.md); it runs nothing, so a worker shares no state."""


def _context() -> Any:
    """Workers forked from a server process that imported :data:`PRELOAD` and did nothing else.

    Each attempt is still a process of its own (a crash or a leaked thread touches no other trial),
    as with ``spawn``, without importing torch again. ``QCSANE_SWEEP_START=spawn`` starts each worker
    as a new interpreter instead (where ``fork`` is unavailable).
    """
    method = os.environ.get("QCSANE_SWEEP_START", "forkserver")
    if method not in mp.get_all_start_methods():
        raise ConfigError(
            f"QCSANE_SWEEP_START={method!r}: this platform starts processes by {mp.get_all_start_methods()}"
        )
    ctx = mp.get_context(method)
    if method == "forkserver":
        ctx.set_forkserver_preload(list(PRELOAD))
    return ctx


def _environ(threads: int) -> dict[str, str]:
    """The environment of a worker: the sweep's, with OpenMP/BLAS pools of ``threads`` threads unless set."""
    environ = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        environ.setdefault(k, str(threads))
    return environ


def _start(proc: Any, environ: dict[str, str]) -> None:
    """Start a worker; a spawned one, or the fork server started now, reads the pool sizes at its imports."""
    added = [k for k in environ if k not in os.environ]
    os.environ.update({k: environ[k] for k in added})
    try:
        proc.start()
    finally:
        for k in added:
            os.environ.pop(k, None)


def _outcome(spec: Spec, trial: Trial, attempt: int, code: int | None) -> Outcome:
    run_dir = spec.out / trial.dir
    if code == EXIT_DONE:
        return Outcome(trial, "done", attempt)
    if code == EXIT_LOCKED:
        return Outcome(trial, "running", attempt, trial_status(spec, trial)[1])
    if code == EXIT_INTERRUPTED:
        return Outcome(trial, "interrupted", attempt, "interrupted; a rerun resumes it")
    if code in (EXIT_FAILED, EXIT_REFUSED):
        return Outcome(trial, "failed", attempt, read_state(run_dir).get("error"))
    # killed by a signal (kill -9, the OOM killer) or died before it could say: the sweep records it
    record_exit(run_dir, code, "died without recording its end")
    return Outcome(trial, "failed", attempt, read_state(run_dir).get("error"))


# ---------------------------------------------------------------------- Ray Tune
STEP_S = 2.0
"""A Ray trial reports to Tune this often while it trains, so Tune can stop it between reports."""


def _ray_trainable(spec: Spec, trials: dict[str, Trial]) -> Any:
    """A Tune class trainable running :func:`run_trial` in a thread of its own.

    Tune stops a trial (Ctrl-C of the sweep, the end of the experiment) by calling
    ``cleanup``, which sets the trainer's stop event and waits for it: the run finishes its
    step and update round and saves a checkpoint, as on Ctrl-C at a terminal (Tune runs the
    trial outside the main thread, where no signal handler reaches it). A retry (another
    actor, on whichever node) resumes from the run directory's checkpoint. A directory still
    held (the process of a node that Ray lost may still run for a moment; on another host its
    lease stays live until its heartbeat stops) is waited for, up to the lease timeout,
    rather than failing the retry at once.
    """
    from ray import tune

    class QcsaneTrial(tune.Trainable):  # type: ignore[misc]
        def setup(self, config: dict[str, Any]) -> None:
            import torch

            torch.set_num_threads(int(spec.resources["cpus"]))
            self.trial = trials[config["trial"]]
            self.stop_event = threading.Event()
            self.outcome: dict[str, Any] = {}
            self.worker = threading.Thread(target=self._work, name=f"qcsane-trial:{self.trial.dir}", daemon=True)
            self.worker.start()

        def _work(self) -> None:
            import socket

            deadline = time.time() + lease_timeout() + 2 * HEARTBEAT_S
            while True:
                try:
                    state = run_trial(spec, self.trial, stop=self.stop_event)
                    self.outcome = {"state": state, "node": socket.gethostname()}
                    return
                except TrialInterrupted:
                    self.outcome = {"interrupted": True}
                    return
                except RunDirLocked as exc:
                    if time.time() > deadline or self.stop_event.is_set():
                        self.outcome = {"error": str(exc)}
                        return
                    time.sleep(1.0)
                except BaseException as exc:  # noqa: BLE001 - reported to Tune, which retries
                    self.outcome = {"error": f"{type(exc).__name__}: {exc}"}
                    return

        def step(self) -> dict[str, Any]:
            self.worker.join(timeout=STEP_S)
            if self.worker.is_alive():
                return {"running": 1}
            if "error" in self.outcome:
                raise RuntimeError(self.outcome["error"])  # Tune retries it (FailureConfig)
            if self.outcome.get("interrupted"):
                return {"done": True, "interrupted": 1}
            state = self.outcome["state"]
            if state.get("status") != "done":
                raise RuntimeError(state.get("error") or "trial failed")
            return {"done": True, "state": json.dumps(state, default=str), "node": self.outcome["node"]}

        def cleanup(self) -> None:
            self.stop_event.set()  # a graceful stop: the trainer checkpoints and returns
            self.worker.join(timeout=lease_timeout())

    return QcsaneTrial


def run_ray(spec: Spec, trials: list[Trial], workers: int | None, address: str | None) -> list[Outcome]:
    """Run ``trials`` as one Ray Tune grid; joins the cluster at ``address`` or starts Ray on 127.0.0.1.

    Raises KeyboardInterrupt after Tune stopped the trials on Ctrl-C, :class:`Terminated` on SIGTERM
    (each trial saved its checkpoint).
    """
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
            ray.init(  # "local": a new instance here, never silently joining a cluster another process started
                address="local",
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
        with on_sigterm(forward=signal.SIGUSR1) as terminated:  # Tune's graceful stop, whatever SIGINT's disposition
            results = tuner.fit()
    finally:
        if started:
            ray.shutdown()
    _record_remote(spec, {t.dir: t for t in trials}, results)
    outcomes = []
    for t in trials:
        status, detail = trial_status(spec, t)
        state = read_state(spec.out / t.dir)
        if state.get("status") == "interrupted":
            status = "interrupted"
        outcomes.append(Outcome(t, status, int(state.get("attempts", 0)), detail))
    if any(o.status == "interrupted" for o in outcomes):
        raise Terminated if terminated else KeyboardInterrupt
    return outcomes


def _record_remote(spec: Spec, trials: dict[str, Trial], results: Any) -> None:
    """What Tune reported of each trial, written here where the trial's own files are not (no shared storage).

    A trial that finished on another node, whose directory this machine cannot see, gets
    its ``trial.json`` as Tune reported it (with the node that holds its files), so ``sweep
    status`` here counts it done; one Tune gave up on gets its error.
    """
    for result in results:
        name = (result.config or {}).get("trial")
        if name not in trials:
            continue
        run_dir = spec.out / name
        local = read_state(run_dir)
        metrics = result.metrics or {}
        if "state" in metrics and local.get("status") != "done":
            remote = json.loads(metrics["state"])
            remote["files_on"] = metrics.get("node")
            run_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_json(run_dir / "trial.json", remote)
        elif result.error is not None and local.get("status") in (None, "running"):
            local.update(status="failed", error=f"Ray Tune: {result.error}")
            run_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_json(run_dir / "trial.json", local)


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
        raise QcsaneError("workers must be at least 1")
    if backend == "local":  # here, the trials' device must exist here (on Ray, on the nodes)
        try:
            spec.runtime.torch_device()
        except ConfigError as exc:
            raise SpecError(f"runtime: {exc}") from None
    spec.out.mkdir(parents=True, exist_ok=True)
    skipped, todo = [], []
    for t in spec.trials():
        status, detail = trial_status(spec, t)
        if status in ("done", "running"):
            skipped.append(Outcome(t, status, int(read_state(spec.out / t.dir).get("attempts", 0)), detail))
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
