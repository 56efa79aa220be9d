"""Nothing lost, nothing silently wrong: a process killed at any write point resumes to the uninterrupted result.

The helper runs the work in a forked child that counts the package's write points (the two
primitives of :mod:`qcsane.files` every write goes through: the commit of a whole file or
folder, and an append) and dies (``os._exit``) at the k-th one, before that write takes
effect (an append is cut in half first). Then a fresh child continues as a user would
(``--resume``, or the sweep again), and the files must equal those of an uninterrupted run.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from qcsane import files
from qcsane.files import read_csv
from qcsane.model_file import read_model

FORK = mp.get_context("fork")  # a child starts in milliseconds, with the package imported
DIED = 137
QUICK = dict(steps_per_epoch=60, start_steps=30, update_every=30, batch_size=16, max_ep_len=30)
"""A run of a second or two: every write point of a run, few updates between them."""


def _die_at(k: int | None, counter: Path) -> None:
    """Patch the write primitives of this (child) process: count every write, die at the k-th."""
    real_commit, real_append = files._commit, files._append
    calls = [0]

    def tick() -> None:
        calls[0] += 1
        counter.write_text(str(calls[0]))  # a plain write, not one of the counted ones
        if calls[0] == k:
            os._exit(DIED)

    def commit(tmp: Path, path: Path) -> None:
        tick()
        real_commit(tmp, path)

    def append(path: Path, text: str) -> None:
        if calls[0] + 1 == k:  # a torn append: half of it reaches the file, then the process dies
            with open(path, "a") as fh:
                fh.write(text[: len(text) // 2])
        tick()
        real_append(path, text)

    files._commit, files._append = commit, append  # type: ignore[assignment]


def _child(work: Callable[[], Any], k: int | None, counter: Path) -> None:
    _die_at(k, counter)
    work()
    os._exit(0)


def run_child(work: Callable[[], Any], k: int | None, tmp: Path) -> tuple[int | None, int]:
    """(exit code, writes counted) of ``work`` in a forked child that dies at write k (None: never)."""
    return run_children([(work, k)], tmp)[0]


def run_children(jobs: list[tuple[Callable[[], Any], int | None]], tmp: Path) -> list[tuple[int | None, int]]:
    """:func:`run_child` for every job, as many at a time as there are cores."""
    results: list[tuple[int | None, int]] = []
    width = os.cpu_count() or 1
    for start in range(0, len(jobs), width):
        procs = []
        for i, (work, k) in enumerate(jobs[start : start + width], start):
            counter = tmp / f"writes{i}.txt"
            counter.write_text("0")
            proc = FORK.Process(target=_child, args=(work, k, counter))
            proc.start()
            procs.append((proc, counter))
        for proc, counter in procs:
            proc.join(timeout=600)
            results.append((proc.exitcode, int(counter.read_text())))
    return results


def comparable(path: Path) -> list[dict[str, str]]:
    return [{k: v for k, v in r.items() if k not in ("time_s", "fps")} for r in read_csv(path)]


def same_model(a: Path, b: Path) -> bool:
    sa, sb = (read_model(p)[2] for p in (a, b))
    return sa["selected"] == sb["selected"] and all(
        torch.equal(x, y)
        for net in ("actor", "critic", "critic_target")
        for x, y in zip(sa[net].values(), sb[net].values())
    )


# ---------------------------------------------------------------------- training
def _train(run: Path, fields: dict[str, Any]) -> Callable[[], None]:
    def work() -> None:
        from qcsane import QCSANE, Config, Runtime
        from qcsane.train import Trainer

        torch.set_num_threads(1)
        agent = QCSANE("InvertedPendulum-v5", Config.preset("qc-sane", **fields), Runtime("cpu", "stacked"))
        resume = (run / "checkpoint.json").exists()  # what a user does after a crash
        Trainer(agent, run_dir=run, resume=resume, overwrite=not resume, tensorboard=False).run()

    return work


@pytest.mark.slow
def test_training_killed_at_every_write_point_resumes_to_the_same_run(tmp_path, tiny, record_property) -> None:
    fields = tiny(epochs=3, seed=5, hidden_sizes=(8, 8), num_test_episodes=1, update_after=120, spike_ts=3, **QUICK)
    code, writes = run_child(_train(tmp_path / "whole", fields), None, tmp_path)
    assert code == 0 and writes > 10
    points = range(1, writes + 1)
    died = run_children([(_train(tmp_path / f"k{k}", fields), k) for k in points], tmp_path)
    assert [code for code, _ in died] == [DIED] * writes
    resumed = run_children([(_train(tmp_path / f"k{k}", fields), None) for k in points], tmp_path)
    assert [code for code, _ in resumed] == [0] * writes
    survived = 0
    for k in points:
        run = tmp_path / f"k{k}"
        assert comparable(run / "metrics.csv") == comparable(tmp_path / "whole" / "metrics.csv"), k
        for name in ("model_last.pt", "model_best.pt"):
            assert same_model(run / name, tmp_path / "whole" / name), (k, name)
        survived += 1
    record_property("write_points_survived", f"{survived} of {writes}")  # in the JUnit report, not the terminal


# ---------------------------------------------------------------------- a sweep trial with its studies
def _trial(spec_file: Path) -> Callable[[], None]:
    def work() -> None:
        from qcsane.sweep import load_spec, run_trial

        torch.set_num_threads(1)
        spec = load_spec(spec_file)
        state = run_trial(spec, spec.trials()[0])
        assert state["status"] == "done", state.get("error")

    return work


@pytest.mark.slow
def test_a_sweep_trial_killed_at_every_write_point_ends_like_an_uninterrupted_one(
    tmp_path, tiny_spec, record_property
) -> None:
    studies = {
        "evaluate": {"episodes": 1},
        "robustness": {"sigmas": [0.5], "seeds": 1, "episodes": 2, "dims": "0,1"},
    }
    grid = {"variant": ["sac"], "seed": [0]}
    base = {**QUICK, "update_after": 60}
    (tmp_path / "whole").mkdir()
    tiny_spec(tmp_path / "whole", base=base, grid=grid, studies=studies)
    code, writes = run_child(_trial(tmp_path / "whole" / "sweep.yaml"), None, tmp_path)
    assert code == 0
    want = next((tmp_path / "whole" / "out").rglob("trial.json")).parent
    points = range(1, writes + 1)
    for k in points:
        (tmp_path / f"k{k}").mkdir()
        tiny_spec(tmp_path / f"k{k}", base=base, grid=grid, studies=studies)
    died = run_children([(_trial(tmp_path / f"k{k}" / "sweep.yaml"), k) for k in points], tmp_path)
    assert [code for code, _ in died] == [DIED] * writes
    rerun = run_children([(_trial(tmp_path / f"k{k}" / "sweep.yaml"), None) for k in points], tmp_path)
    assert [code for code, _ in rerun] == [0] * writes
    survived = 0
    for k in points:
        got = next((tmp_path / f"k{k}" / "out").rglob("trial.json")).parent
        assert comparable(got / "metrics.csv") == comparable(want / "metrics.csv"), k
        assert same_model(got / "model_last.pt", want / "model_last.pt"), k
        assert read_csv(got / "robustness.csv") == read_csv(want / "robustness.csv"), k
        assert json.loads((got / "evaluate.json").read_text()) == json.loads((want / "evaluate.json").read_text())
        assert json.loads((got / "trial.json").read_text())["status"] == "done"
        assert not (got / "robustness_partial.jsonl").exists()
        survived += 1
    record_property("write_points_survived", f"{survived} of {writes}")


# ---------------------------------------------------------------------- the failures seen, one by one
@pytest.mark.slow
def test_metrics_csv_never_lags_the_checkpoint(tmp_path, tiny_agent) -> None:
    """A crash after the last epoch's checkpoint but before its row reached metrics.csv loses no row."""
    from qcsane.train import Trainer

    Trainer(tiny_agent(epochs=2), run_dir=tmp_path / "run", tensorboard=False).run()
    rows = read_csv(tmp_path / "run" / "metrics.csv")
    files.write_csv(tmp_path / "run" / "metrics.csv", rows[:1])  # the file as such a crash left it
    resumed = Trainer(tiny_agent(epochs=2), run_dir=tmp_path / "run", resume=True, tensorboard=False)
    resumed.run()
    assert read_csv(tmp_path / "run" / "metrics.csv") == rows


@pytest.mark.slow
def test_a_stop_during_the_end_of_epoch_test_never_rewrites_the_live_checkpoint(tmp_path, tiny_agent) -> None:
    import signal

    from qcsane import rundir
    from qcsane.train import Trainer, checkpoint

    trainer = Trainer(tiny_agent(epochs=2), run_dir=tmp_path / "run", tensorboard=False)
    real_step = trainer.test_envs[0].step
    steps = [0]

    def step(action):  # Ctrl-C while the first epoch's agents are being tested
        steps[0] += 1
        if steps[0] == 3:
            signal.raise_signal(signal.SIGINT)
        return real_step(action)

    trainer.test_envs[0].step = step  # type: ignore[method-assign]
    saves = []
    real_save = checkpoint.save
    checkpoint.save = lambda run_dir, state, *rest: (saves.append(state.t), real_save(run_dir, state, *rest))[1]  # type: ignore[assignment]
    try:
        trainer.run()
    finally:
        checkpoint.save = real_save  # type: ignore[assignment]
    assert trainer.t == 150 and saves == [150]  # the epoch's checkpoint, once; the stop found it current
    where = rundir.latest(tmp_path / "run")
    assert where is not None and where.folder.name == "checkpoint_000000150"


def test_a_committed_folder_is_never_modified(tmp_path) -> None:
    files.atomic_dir(tmp_path / "c", {"a.bin": lambda fh: fh.write(b"1")})
    with pytest.raises(FileExistsError, match="never modified"):
        files.atomic_dir(tmp_path / "c", {"a.bin": lambda fh: fh.write(b"2")})
    assert (tmp_path / "c" / "a.bin").read_bytes() == b"1"


@pytest.mark.slow
def test_writes_are_durable_in_the_right_order(tmp_path, tiny_agent, monkeypatch) -> None:
    """Each file is fsynced before its rename, the directory after it; the old checkpoint goes last."""
    import shutil
    import threading

    from qcsane.train import Trainer

    # each event with its thread: the lease's heartbeat thread writes run.lease between the trainer's writes
    # on a slow machine, and each thread's own order is what durability needs
    threaded: list[tuple[int, str, str]] = []
    real_fsync, real_replace, real_rmtree = os.fsync, os.replace, shutil.rmtree

    def note(kind: str, path: str) -> None:
        threaded.append((threading.get_ident(), kind, path))

    def fsync(fd: int) -> None:
        note("fsync", os.readlink(f"/proc/self/fd/{fd}"))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", lambda a, b: (note("rename", str(b)), real_replace(a, b))[1])
    monkeypatch.setattr(shutil, "rmtree", lambda p, **kw: (note("remove", str(p)), real_rmtree(p, **kw))[1])
    Trainer(tiny_agent(epochs=2), run_dir=tmp_path / "run", tensorboard=False).run()
    main_thread = threading.get_ident()
    run = str(tmp_path / "run")
    # only the run directory's events count: other threads of this process (torch's compile workers writing
    # their cache) rename files elsewhere at any moment
    ours = [(t, k, p) for t, k, p in threaded if p == run or p.startswith(run + "/")]
    lease = [(k, p) for t, k, p in ours if t != main_thread]
    stray = [e for e in lease if not (Path(e[1]).name.startswith((".run.lease", "run.lease")) or e[1] == run)]
    assert not stray, f"another thread wrote into the run directory: {stray}"
    events = [(k, p) for t, k, p in ours if t == main_thread]
    for i, (kind, path) in enumerate(events):
        if kind == "rename":
            before = events[:i]
            tmp_fsyncs = [p for k, p in before if k == "fsync" and Path(p).name.startswith(f".{Path(path).name}.")]
            assert tmp_fsyncs, f"{path} renamed before its temp file was fsynced"
            assert events[i + 1] == ("fsync", str(Path(path).parent)), f"no directory fsync after renaming {path}"
    second = events.index(("rename", f"{run}/checkpoint_000000300"))
    pointer = next(i for i, e in enumerate(events) if e == ("rename", f"{run}/checkpoint.json") and i > second)
    removed = events.index(("remove", f"{run}/checkpoint_000000150"))
    assert second < pointer < removed  # the previous checkpoint is removed only once the new one is durable
    assert ("fsync", f"{run}/checkpoint_000000300") not in events  # its temp name was fsynced, then renamed
    assert any(k == "fsync" and Path(p).name.startswith(".checkpoint_000000300.") for k, p in events[:second])


def test_a_torn_last_line_of_the_partial_grid_is_repaired(tmp_path) -> None:
    partial = tmp_path / "p.jsonl"
    partial.write_text('{"header": 1}\n{"i": 0, "return": 1.0, "length": 3}\n{"i": 1, "ret')
    files.repair_lines(partial)
    files.append_lines(partial, ['{"i": 1, "return": 2.0, "length": 4}'])
    assert [json.loads(line)["i"] for line in partial.read_text().splitlines()[1:]] == [0, 1]


@pytest.mark.slow
def test_robustness_settings_and_summary_are_one_unit(tmp_path, tiny_agent, monkeypatch) -> None:
    """A crash after a new grid's summary but before its record leaves the old grid whole, and the cache knows."""
    from qcsane.studies.paper import robustness as rb
    from qcsane.studies.paper import robustness_run as rrun

    run = tmp_path / "run"
    tiny_agent(epochs=1).learn(run_dir=run, tensorboard=False)
    first = rb.grid_params(sigmas=(0.5,), seeds=1, episodes=1, dims="0")
    summary = rrun.run_robustness(run, first, workers=1, show_progress=False)["summary"]
    second = rb.grid_params(sigmas=(0.9,), seeds=1, episodes=1, dims="0")
    real = rrun.atomic_write_json

    def crash_before_the_record(path, obj):
        if Path(path).name == "robustness.json":
            raise SystemExit("crash")
        return real(path, obj)

    monkeypatch.setattr(rrun, "atomic_write_json", crash_before_the_record)
    with pytest.raises(SystemExit):
        rrun.run_robustness(run, second, workers=1, show_progress=False)
    assert rb.read_summary(run) == summary  # the committed grid, not the new CSV beside it
    assert rrun.cached_or_run(run, first, 1, tmp_path / "elsewhere") == summary
    assert not (tmp_path / "elsewhere").exists()  # the run's own grid: nothing computed
    assert {r["sigma"] for r in rb.read_csv(run / "robustness_summary.csv")} == {"0.0", "0.9"}  # the torn state


@pytest.mark.slow
def test_a_robustness_grid_beside_a_writer_is_refused(tmp_path, tiny_agent, hold_lock, capsys) -> None:
    from qcsane.cli import main

    run = tmp_path / "run"
    tiny_agent(epochs=1).learn(run_dir=run, tensorboard=False)
    holder = hold_lock(run)
    assert main(["robustness", str(run), "--seeds", "1", "--episodes", "1", "--dims", "0", "--no-progress"]) == 2
    assert f"in use by pid {holder.pid}" in capsys.readouterr().err
    assert not (run / "robustness_partial.jsonl").exists()


def test_fork_helper_counts_and_dies(tmp_path) -> None:
    """The helper itself: a child dies at the requested write and not before."""

    def work() -> None:
        for i in range(3):
            files.atomic_write_bytes(tmp_path / f"f{i}", b"x")

    assert run_child(work, None, tmp_path) == (0, 3)
    assert run_child(work, 2, tmp_path) == (DIED, 2)
    assert (tmp_path / "f0").exists()
    np.testing.assert_equal(sorted(p.name for p in tmp_path.glob("f*")), ["f0", "f1", "f2"])  # from the first run
