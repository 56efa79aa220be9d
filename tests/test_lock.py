"""One writer per run directory: the kernel lock on this host, the lease across hosts, and a stress test."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from qcsane.cli import main
from qcsane.rundir.lock import LEASE_NAME, LOCK_NAME, RunDirLocked, RunLock, lock_state
from qcsane.train import Trainer


@pytest.mark.slow
def test_a_live_holder_refuses_every_other_writer_and_kill_9_frees_it(tmp_path, tiny_agent, hold_lock, capsys) -> None:
    run = tmp_path / "run"
    agent = tiny_agent(steps_per_epoch=100, epochs=1, start_steps=50, update_after=50)
    Trainer(agent, run_dir=run, tensorboard=False).run()
    before = sorted(p.name for p in run.iterdir())
    holder = hold_lock(run)
    try:
        with pytest.raises(RunDirLocked, match=f"in use by pid {holder.pid} on {os.uname().nodename}"):
            Trainer(agent, run_dir=run, overwrite=True, tensorboard=False)
        assert sorted(p.name for p in run.iterdir()) == before  # nothing deleted (the lease a release keeps)
        assert main(["train", "--resume", str(run), "--no-progress"]) == 2
        assert f"in use by pid {holder.pid}" in capsys.readouterr().err
        assert lock_state(run)[0] == "live"
    finally:
        holder.send_signal(signal.SIGKILL)  # the kernel releases the lock of a dead process
        holder.wait()
    assert lock_state(run)[0] == "stale"
    Trainer(agent, run_dir=run, overwrite=True, tensorboard=False).run()  # taken over at once
    state, last = lock_state(run)  # released: free, naming its last holder for a successor's messages
    assert state == "free" and last is not None and last["pid"] == os.getpid() and "released" in last
    assert (run / LOCK_NAME).exists()  # the lock file itself stays
    with RunLock(run), RunLock(run):  # re-entrant within one process
        assert lock_state(run)[0] == "live"
    assert lock_state(run)[0] == "free"


def test_a_lock_file_of_an_older_version_held_by_a_live_process_is_respected(tmp_path) -> None:
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        tmp_path.joinpath(LOCK_NAME).write_text(json.dumps({"pid": holder.pid, "host": os.uname().nodename, "time": 0}))
        with pytest.raises(RunDirLocked, match=f"pid {holder.pid}"):
            RunLock(tmp_path).acquire()
    finally:
        holder.kill()
        holder.wait()
    RunLock(tmp_path).acquire().release()


def write_lease(run: Path, host: str, age_s: float) -> None:
    run.mkdir(parents=True, exist_ok=True)
    lease = {"pid": 4242, "host": host, "start": "1", "since": time.time() - age_s, "heartbeat": time.time() - age_s}
    (run / LEASE_NAME).write_text(json.dumps({**lease, "token": "theirs"}))


def test_a_lease_of_another_host_is_live_until_its_heartbeat_is_older_than_the_timeout(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("QCSANE_LEASE_TIMEOUT", "30")
    write_lease(tmp_path, "elsewhere", age_s=5)
    with pytest.raises(RunDirLocked, match=r"pid 4242 on elsewhere \(since .*, last heartbeat 5 s ago\)"):
        RunLock(tmp_path).acquire()
    write_lease(tmp_path, "elsewhere", age_s=31)
    assert lock_state(tmp_path)[0] == "stale"
    with RunLock(tmp_path):
        assert json.loads((tmp_path / LEASE_NAME).read_text())["host"] == os.uname().nodename


def test_a_holder_whose_lease_was_taken_over_stops_writing(tmp_path) -> None:
    lock = RunLock(tmp_path, heartbeat_s=0.05).acquire()
    try:
        lock.check()
        write_lease(tmp_path, "elsewhere", age_s=0)  # another host took over while this one stalled
        deadline = time.time() + 5
        while lock.lost is None and time.time() < deadline:
            time.sleep(0.02)
        with pytest.raises(Exception, match="lost the lock .* to pid 4242 on elsewhere"):
            lock.check()
    finally:
        lock.release()
    assert json.loads((tmp_path / LEASE_NAME).read_text())["token"] == "theirs"  # not ours to remove


def test_the_heartbeat_refreshes_the_lease(tmp_path) -> None:
    with RunLock(tmp_path, heartbeat_s=0.05):
        first = json.loads((tmp_path / LEASE_NAME).read_text())["heartbeat"]
        time.sleep(0.3)
        assert json.loads((tmp_path / LEASE_NAME).read_text())["heartbeat"] > first


STRESS = textwrap.dedent(
    """
    import json, os, sys, time
    from qcsane.rundir.lock import RunDirLocked, RunLock
    run, out, go = sys.argv[1], sys.argv[2], sys.argv[3]
    open(out + ".ready", "w").close()  # imported: a busy machine can take longer than the whole window
    while not os.path.exists(go) or not open(go).read():
        time.sleep(0.01)
    until = float(open(go).read())
    intervals = []
    while time.time() < until:
        lock = RunLock(run, heartbeat_s=3600)
        try:
            lock.acquire()
        except RunDirLocked:
            continue
        start = time.monotonic_ns()
        time.sleep(0.0005)
        end = time.monotonic_ns()
        lock.release()
        intervals.append((start, end))
    json.dump(intervals, open(out, "w"))
    """
)


@pytest.mark.slow
def test_two_processes_never_hold_one_lock_at_the_same_time(tmp_path) -> None:
    """Two processes take and release one run lock for 10 s; their hold intervals never overlap."""
    go = tmp_path / "go"
    procs = [
        subprocess.Popen([sys.executable, "-c", STRESS, str(tmp_path / "run"), str(tmp_path / f"{k}.json"), str(go)])
        for k in range(2)
    ]
    deadline = time.time() + 300
    while not all((tmp_path / f"{k}.json.ready").exists() for k in range(2)):  # both imported, then the window
        assert time.time() < deadline and all(p.poll() is None for p in procs), "a stress process did not start"
        time.sleep(0.05)
    (tmp_path / "go.tmp").write_text(str(time.time() + 10))
    (tmp_path / "go.tmp").rename(go)
    for p in procs:
        assert p.wait(timeout=120) == 0
    holds = [[tuple(i) for i in json.loads((tmp_path / f"{k}.json").read_text())] for k in range(2)]
    assert min(len(h) for h in holds) > 20, [len(h) for h in holds]  # both held it, many times (about 100 each here)
    merged = sorted(holds[0] + holds[1])
    overlaps = sum(1 for (_, end), (start, _) in zip(merged, merged[1:]) if start < end)
    assert overlaps == 0
    print(f"lock stress: {len(holds[0])} + {len(holds[1])} holds in 10 s, {overlaps} overlaps")


def test_a_holder_that_lost_its_lease_writes_nothing_more(tmp_path, tiny_agent, monkeypatch) -> None:
    """The takeover of issue 30: after its lease went to another host, nothing of the run directory changes."""
    from qcsane.train import diagnostics

    agent = tiny_agent("sac", epochs=3)
    run = tmp_path / "run"
    trainer = Trainer(agent, run_dir=run)
    before: dict[str, tuple[int, int]] = {}
    real = diagnostics.epoch_diagnostics

    def take_over_in_epoch_two(model, buffer, trajectories, epoch):  # another host resumes this run meanwhile
        if epoch == 1:
            write_lease(run, "elsewhere", age_s=0)
            before.update({str(p.relative_to(run)): (p.stat().st_size, p.stat().st_mtime_ns) for p in _files(run)})
        return real(model, buffer, trajectories, epoch)

    monkeypatch.setattr(diagnostics, "epoch_diagnostics", take_over_in_epoch_two)
    with pytest.raises(Exception, match="lost the lock .* to pid 4242 on elsewhere.*stopping without writing"):
        trainer.run()
    after = {str(p.relative_to(run)): (p.stat().st_size, p.stat().st_mtime_ns) for p in _files(run)}
    assert before and after == before  # metrics.csv, TensorBoard, models, checkpoint: untouched
    assert json.loads((run / LEASE_NAME).read_text())["token"] == "theirs"


def _files(run: Path) -> list[Path]:
    return sorted(p for p in run.rglob("*") if p.is_file() and p.name not in (LEASE_NAME, LOCK_NAME))


@pytest.mark.parametrize("value", ["5", "29.9", "nan", "soon"])
def test_a_lease_timeout_shorter_than_three_heartbeats_is_refused(tmp_path, monkeypatch, value) -> None:
    from qcsane.rundir.lock import lease_timeout

    monkeypatch.setenv("QCSANE_LEASE_TIMEOUT", value)
    with pytest.raises(Exception, match="QCSANE_LEASE_TIMEOUT must be"):
        lease_timeout()
    monkeypatch.setenv("QCSANE_LEASE_TIMEOUT", "30")
    assert lease_timeout() == 30.0
