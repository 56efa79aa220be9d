"""A holder that lost its lease touches nothing it no longer owns; a second signal says what it cost.

The paused-holder test runs two holders of one run directory as forked children with the kernel lock
patched out and a hostname each, as two hosts on a filesystem whose locks do not cross hosts: the lease
alone must protect. Holder A is stopped (SIGSTOP, as a suspended VM) at one step of its second checkpoint
save; holder B takes the stale lease, resumes and finishes the run; then A is woken. Every file B left
must be byte-identical after A exits, and A must exit 2 with one line that names B.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from qcsane.cli import main
from tests.test_cli import TRAIN

FORK = mp.get_context("fork")
LONG = [*TRAIN[: TRAIN.index("--total-steps")], "--total-steps", "300", *TRAIN[TRAIN.index("--total-steps") + 2 :]]
"""Three epochs of 100 steps: three checkpoint saves, the second one paused."""
POINTS = ("before the folder", "after the folder", "before the pointer", "before the deletion")


def _as_host(host: str) -> None:
    """This (child) process is on ``host``, and its kernel lock excludes nothing; heartbeats every 0.1 s."""
    from qcsane.rundir import lock

    os.environ["QCSANE_LEASE_TIMEOUT"] = "0.5"
    lock.HEARTBEAT_S = 0.1
    lock.fcntl.flock = lambda fd, op: None  # type: ignore[assignment]
    lock.socket.gethostname = lambda: host  # type: ignore[assignment]


def _pause_at(point: str, flag: Path) -> None:
    """Stop this process at ``point`` of its second checkpoint save, after saying so in ``flag``."""
    import shutil
    import tempfile

    from qcsane.train import checkpoint

    saves = [0]
    real_save, real_dir, real_json = checkpoint.save, checkpoint.atomic_dir, checkpoint.atomic_write_json
    real_mkdtemp, real_rmtree = tempfile.mkdtemp, shutil.rmtree

    def stop(here: str) -> None:
        if here == point and saves[0] == 2 and not flag.exists():
            flag.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGSTOP)

    def save(*args, **kwargs):
        saves[0] += 1
        return real_save(*args, **kwargs)

    def atomic_dir(path, files, fence=None):
        stop("before the folder")
        return real_dir(path, files, fence)

    def mkdtemp(*args, **kwargs):
        made = real_mkdtemp(*args, **kwargs)
        if Path(made).name.startswith(".checkpoint_"):
            stop("after the folder")
        return made

    def atomic_write_json(path, obj, fence=None):
        stop("before the pointer")
        return real_json(path, obj, fence)

    def rmtree(path, *args, **kwargs):
        if Path(path).name.startswith("checkpoint_"):
            stop("before the deletion")
        return real_rmtree(path, *args, **kwargs)

    checkpoint.save, checkpoint.atomic_dir, checkpoint.atomic_write_json = save, atomic_dir, atomic_write_json
    tempfile.mkdtemp, shutil.rmtree = mkdtemp, rmtree  # type: ignore[assignment]


def _holder(host: str, argv: list[str], log: Path, point: str | None, flag: Path) -> None:
    out = open(log, "w", buffering=1)  # noqa: SIM115 (the child's output until os._exit)
    os.dup2(out.fileno(), 1)
    os.dup2(out.fileno(), 2)
    sys.stdout = sys.stderr = out
    _as_host(host)
    if point is not None:
        _pause_at(point, flag)
    code = main(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _files(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


@pytest.mark.slow
@pytest.mark.parametrize("point", POINTS)
def test_a_woken_holder_leaves_the_new_holders_files_byte_identical_and_names_it(tmp_path, point) -> None:
    run, flag = tmp_path / "run", tmp_path / "paused"
    argv = [*LONG, "--out", str(run), "--no-progress"]
    a = FORK.Process(target=_holder, args=("host-a", argv, tmp_path / "a.log", point, flag), daemon=True)
    a.start()
    try:
        _take_over_then_wake(a, run, flag, tmp_path)
    finally:
        if a.is_alive():  # a failed check must not leave a stopped process behind
            os.kill(a.pid, signal.SIGCONT)
            a.kill()


def _take_over_then_wake(a, run: Path, flag: Path, tmp_path: Path) -> None:
    deadline = time.time() + 120
    while not flag.exists():
        assert a.is_alive() and time.time() < deadline, (tmp_path / "a.log").read_text()
        time.sleep(0.02)
    time.sleep(0.7)  # A's heartbeat is now older than the lease timeout: stale for another host
    argv = ["train", "--resume", str(run), "--no-progress"]
    b = FORK.Process(target=_holder, args=("host-b", argv, tmp_path / "b.log", None, flag), daemon=True)
    b.start()
    b.join(120)
    assert b.exitcode == 0, (tmp_path / "b.log").read_text()
    done = _files(run)
    assert "done: step 300" in (tmp_path / "b.log").read_text()
    os.kill(a.pid, signal.SIGCONT)
    a.join(120)
    err = (tmp_path / "a.log").read_text().strip().splitlines()
    assert a.exitcode == 2, err
    assert "Traceback" not in "\n".join(err) and err[-1].startswith("qcsane train: error: lost the lock of")
    assert f"to pid {b.pid} on host-b" in err[-1] and "released" in err[-1]
    assert _files(run) == done  # checkpoints, pointer, metrics, models, TensorBoard, config.json, the lease


def test_config_json_is_never_written_without_the_lease(tmp_path, tiny_agent) -> None:
    from qcsane.errors import TrainingError
    from qcsane.train.loop import Trainer
    from tests.test_lock import write_lease

    run = tmp_path / "run"
    trainer = Trainer(tiny_agent("sac", epochs=1), run_dir=run, tensorboard=False)
    before = (run / "config.json").read_bytes()
    write_lease(run, "elsewhere", age_s=0)  # another host took the run over before this one's first step
    with pytest.raises(TrainingError, match="lost the lock .* to pid 4242 on elsewhere"):
        trainer.run(total_steps=250)  # a budget config.json does not record yet: _record_budget would write it
    assert (run / "config.json").read_bytes() == before


STORM = """
import os, signal, sys, time, threading
from qcsane.cli import main
from qcsane.model import Model
real = Model.update
def slow(self, batch):  # an update step longer than the signals' spacing
    time.sleep(0.15)
    return real(self, batch)
Model.update = slow
def storm():
    while not os.path.exists(sys.argv[1] + "/config.json"):
        time.sleep(0.01)
    time.sleep(float(sys.argv[2]))
    for _ in range(20):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.1)
threading.Thread(target=storm, daemon=True).start()
sys.exit(main(sys.argv[3:]))
"""


@pytest.mark.slow
def test_a_signal_storm_in_the_update_phase_is_told_apart_from_a_saved_stop(tmp_path) -> None:
    run = tmp_path / "run"
    argv = [*LONG, "--out", str(run), "--no-progress", "--no-tensorboard", "--update-every", "5"]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    # the storm lands in the updates of the first epoch (updates from step 50, every 5 steps): no checkpoint yet
    done = subprocess.run(
        [sys.executable, "-c", STORM, str(run), "1.0", *argv], capture_output=True, text=True, env=env
    )
    err = done.stderr.strip().splitlines()
    assert done.returncode not in (130, 143) and done.returncode == 4, done.stderr
    assert "aborted by a second signal during step" in err[-1] and "no checkpoint was written" in err[-1]
    assert "the run has no checkpoint: it starts again from step 0" in err[-1]
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2  # and indeed there is none
