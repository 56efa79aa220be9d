"""Nothing stale, corrupt or edited is used silently: flipped bits, edited configs, bad trials among good ones."""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from qcsane import rundir
from qcsane.cli import main
from qcsane.files import MANIFEST, SEAL, atomic_dir, unseal, verify_dir
from tests.test_cli import TRAIN


def flip(path: Path, at: float = 0.7) -> None:
    """Change one byte of ``path`` (at a fraction of its length): a bit flip on disk, or an edit."""
    data = bytearray(path.read_bytes())
    data[int(len(data) * at)] ^= 0x01
    path.write_bytes(bytes(data))


def test_a_sealed_file_and_a_manifest_catch_one_changed_byte(tmp_path) -> None:
    from qcsane.errors import CorruptFileError
    from qcsane.files import atomic_write_bytes, sealed

    atomic_write_bytes(tmp_path / "m.pt", sealed(b"weights" * 100))
    assert (tmp_path / "m.pt").read_bytes().startswith(SEAL) and unseal(tmp_path / "m.pt") == b"weights" * 100
    flip(tmp_path / "m.pt")
    with pytest.raises(CorruptFileError, match=r"m.pt: its content does not match the SHA-256"):
        unseal(tmp_path / "m.pt")
    (tmp_path / "old.pt").write_bytes(b"a file from before sealing")  # nothing to verify: read as it is
    assert unseal(tmp_path / "old.pt") == b"a file from before sealing"
    folder = atomic_dir(
        tmp_path / "ckpt", {"a.bin": lambda fh: fh.write(b"x" * 64), "b.bin": lambda fh: fh.write(b"y")}
    )
    assert set(json.loads((folder / MANIFEST).read_text())) == {"a.bin", "b.bin"}
    verify_dir(folder)
    flip(folder / "a.bin")
    with pytest.raises(CorruptFileError, match=r"a.bin: its content does not match the SHA-256 in .*manifest.json"):
        verify_dir(folder)


@pytest.mark.slow
def test_a_flipped_byte_in_a_model_or_a_checkpoint_is_refused_naming_the_file(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    assert main(TRAIN + ["--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    flip(out / "model_best.pt")
    assert main(["evaluate", str(out), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "model_best.pt: its content does not match the SHA-256" in err and len(err.splitlines()) == 1
    where = rundir.latest(out)
    assert where is not None
    flip(where.state)
    assert main(["train", "--resume", str(out), "--no-progress", "--total-steps", "300"]) == 2
    err = capsys.readouterr().err.strip()
    assert "state.pt: its content does not match the SHA-256" in err and len(err.splitlines()) == 1


@pytest.mark.slow
def test_an_edited_config_is_refused_on_resume_and_by_sweep_status(tmp_path, capsys, tiny_spec) -> None:
    out = tmp_path / "run"
    assert main(TRAIN + ["--out", str(out), "--no-progress"]) == 0
    info = json.loads((out / "config.json").read_text())
    info["config"]["gamma"] = 0.98
    (out / "config.json").write_text(json.dumps(info))
    capsys.readouterr()
    assert main(["train", "--resume", str(out), "--no-progress", "--total-steps", "300"]) == 2
    err = capsys.readouterr().err
    assert "differs from the config it trained with: gamma (trained 0.99, now 0.98)" in err
    # a sweep's trial: status reads what the checkpoint says trained, not the edited config.json
    (tmp_path / "sweep").mkdir()
    tiny_spec(tmp_path / "sweep", grid={"variant": ["sac"], "seed": [0]})
    spec_file = tmp_path / "sweep" / "sweep.yaml"
    assert main(["sweep", str(spec_file), "--workers", "1"]) == 0
    from qcsane.sweep.spec import load_spec

    spec = load_spec(spec_file)
    run = spec.out / spec.trials()[0].dir
    info = json.loads((run / "config.json").read_text())
    info["config"]["gamma"] = 0.5
    (run / "config.json").write_text(json.dumps(info))
    capsys.readouterr()
    assert main(["sweep", "status", str(spec_file), "--json"]) == 0
    (trial,) = json.loads(capsys.readouterr().out)["trials"]
    assert trial["status"] == "done"  # trained with the spec's settings, whatever config.json now says


@pytest.mark.slow
def test_one_bad_trial_is_failed_with_its_reason_and_the_rest_of_the_sweep_runs(tmp_path, capsys, tiny_spec):
    from qcsane.sweep.spec import load_spec

    tiny_spec(tmp_path, grid={"variant": ["sac"], "seed": [0, 1, 2]})
    path = tmp_path / "sweep.yaml"
    spec = load_spec(path)
    *damaged, redo = spec.trials()
    assert main(["sweep", str(path), "--workers", "1"]) == 0
    import shutil

    shutil.rmtree(spec.out / redo.dir)  # a trial to do again; the two others are damaged, one file each
    for trial, name in zip(damaged, ("checkpoint.json", "config.json")):
        (spec.out / trial.dir / name).write_text("")
    capsys.readouterr()
    assert main(["sweep", "status", str(path)]) == 3
    out = capsys.readouterr().out
    assert "2 failed" in out and out.count("has unreadable files") == 2
    assert "checkpoint.json" in out and "config.json" in out
    assert main(["sweep", str(path), "--workers", "1"]) == 3  # the other ran; the final state is not all done
    out = capsys.readouterr().out
    assert "1 done, 0 running, 2 failed, 0 pending" in out and "Traceback" not in out
    assert (spec.out / redo.dir / "trial.json").exists()


def _qcsane(*argv: str, limit_bytes: int | None = None, **kw) -> subprocess.CompletedProcess:
    def limit() -> None:
        if limit_bytes is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run(
        [sys.executable, "-m", "qcsane", *argv], capture_output=True, text=True, preexec_fn=limit, timeout=600, **kw
    )


@pytest.mark.slow
def test_machine_faults_are_one_line_and_exit_2_and_lose_nothing(tmp_path, capsys, monkeypatch) -> None:
    out = tmp_path / "run"
    assert main(TRAIN + ["--out", str(out), "--no-progress"]) == 0

    def checkpoint_files() -> dict[str, bytes]:
        return {str(p.relative_to(out)): p.read_bytes() for p in out.glob("checkpoint*") if p.is_file()} | {
            str(p.relative_to(out)): p.read_bytes() for p in out.glob("checkpoint_*/*")
        }

    before = checkpoint_files()
    # a file-size limit (ulimit -f): EFBIG at the first large write
    done = _qcsane("train", "--resume", str(out), "--no-progress", "--total-steps", "300", limit_bytes=20_000)
    assert done.returncode == 2, done.stderr
    err = done.stderr.strip().splitlines()
    assert len(err) == 1 and "File too large" in err[0] and "Traceback" not in done.stderr
    assert checkpoint_files() == before  # the checkpoint, the run's truth, is as it was: the run resumes from it
    assert main(["train", "--resume", str(out), "--no-progress", "--total-steps", "300"]) == 0
    # a read-only folder (EROFS) for a study: one line
    import errno

    from qcsane import files

    def read_only(path, write, fence=None):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    monkeypatch.setattr(files, "atomic_write", read_only)
    capsys.readouterr()
    assert main(["robustness", str(out), "--sigmas", "0.5", "--seeds", "1", "--episodes", "1", "--dims", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("model ") and len(err) == 2  # which model it studies, then the fault in one line
    assert "Read-only file system" in err[1] and "what was written before is intact" in err[1]
    # a reader that leaves (`qcsane info RUN | head -1`): a quiet exit, no traceback
    pipe = subprocess.Popen(
        [sys.executable, "-m", "qcsane", "info", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    assert pipe.stdout is not None and pipe.stderr is not None
    pipe.stdout.close()  # closed before qcsane writes: its first write meets EPIPE
    assert pipe.wait(timeout=120) == 128 + 13 and b"Traceback" not in pipe.stderr.read()


def test_an_environment_that_breaks_its_observation_space_is_named(tiny_agent) -> None:
    import gymnasium as gym
    import numpy as np

    from qcsane.errors import EnvError

    class DropsOne(gym.ObservationWrapper):
        def observation(self, observation):
            return np.asarray(observation)[:-1] if self.env.unwrapped.data.time > 0.1 else observation

    agent = tiny_agent("sac", env=lambda: DropsOne(gym.make("InvertedPendulum-v5")))
    with pytest.raises(EnvError, match=r"returned an observation of shape \(3,\) at step \d+: expected \(4,\)"):
        agent.learn(200)


def test_updates_are_recorded_and_an_untrained_model_is_refused_unless_asked(tmp_path, tiny_agent, capsys) -> None:
    """Issue: deployment round three. The first epoch has no update (update_after beyond it): its model is not
    the best one, whatever its return; export and the studies refuse a model with no update by default."""
    from qcsane.config import Config
    from qcsane.model import Model
    from qcsane.model_file import read_model, updates_by

    agent = tiny_agent("sac", epochs=2, update_after=160)  # epoch 1 (150 steps) has no update
    agent.learn(run_dir=tmp_path / "run")
    rows = agent.trainer.rows  # type: ignore[union-attr]
    assert [r["updates"] for r in rows] == [0, rows[1]["updates"]] and rows[1]["updates"] > 0
    assert agent.updates == rows[1]["updates"] == updates_by(agent.config, 300)
    best = read_model(tmp_path / "run" / "model_best.pt")[2]
    assert best["steps_trained"] == 300 and best["updates"] == agent.updates  # not the untrained epoch-1 model
    fresh = Model(agent.spec, Config(hidden_sizes=(8,), n_agents=1))
    fresh.save(tmp_path / "fresh.pt")
    capsys.readouterr()
    assert main(["energy", str(tmp_path / "fresh.pt"), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "fresh.pt: step 0, 0 gradient updates" in err and "has had no gradient update" in err
    assert "--allow-untrained" in err
    assert main(["attack", str(tmp_path / "fresh.pt"), "--method", "random", "--eps", "0.1", "--episodes", "1"]) == 2
    robustness = ["robustness", str(tmp_path / "fresh.pt"), "--out", str(tmp_path / "rob"), "--seeds", "1"]
    capsys.readouterr()
    assert main([*robustness, "--episodes", "1"]) == 2 and not (tmp_path / "rob").exists()
    assert "has had no gradient update" in capsys.readouterr().err
    assert main(["energy", str(tmp_path / "fresh.pt"), "--episodes", "1", "--allow-untrained", "--json"]) == 0
    assert "step 0, 0 gradient updates" in capsys.readouterr().err
    # files from before updates were recorded: derived from the step and the schedule
    c = Config(update_after=1000, update_every=50)
    assert [updates_by(c, s) for s in (0, 1000, 1001, 1050, 1051)] == [0, 0, 50, 50, 100]


@pytest.mark.slow  # 8 s: two retrains
def test_reproduce_retrains_a_run_and_names_the_first_difference(tmp_path, capsys) -> None:
    from qcsane.files import read_csv, write_csv
    from qcsane.studies.analysis.reproduce import RESULT

    run = tmp_path / "run"
    assert main([*TRAIN, "--out", str(run)]) == 0
    assert main(["reproduce", str(run), "--epochs", "2"]) == 0
    assert "reproduced bit for bit at" in capsys.readouterr().out
    result = json.loads((run / RESULT).read_text())
    assert result["bit_for_bit"] and result["rows"] == 2 and "loss_q" in result["columns"]
    assert "time_s" not in result["columns"] and result["cpu"]
    rows = read_csv(run / rundir.METRICS)
    recorded = rows[1]["loss_q"]
    rows[1]["loss_q"] = str(float(recorded) * (1 + 2e-7))  # a few float32 ulps: a logged mean summed otherwise
    write_csv(run / rundir.METRICS, rows)
    assert main(["reproduce", str(run), "--epochs", "2"]) == 0
    assert "reproduced to rounding at" in capsys.readouterr().out
    rows[1]["loss_q"] = str(float(recorded) * 1.001)  # as a change of the code would move it
    write_csv(run / rundir.METRICS, rows)
    assert main(["reproduce", str(run), "--epochs", "2"]) == 0
    out = capsys.readouterr().out
    assert "not reproduced at" in out and "first at step 200, loss_q" in out and "loss_q 1.0e-03" in out
    result = json.loads((run / RESULT).read_text())
    assert not result["bit_for_bit"] and result["first_difference"]["now"] == float(recorded)
    from qcsane.studies.analysis.report import build_report

    report = build_report(tmp_path).read_text()  # the verdict stands beside the run's commit
    assert "1 of 1 checked at " in report and "0 bit for bit, 1 differ (largest relative: loss_q 1.0e-03) |" in report
    good = (run / RESULT).read_text()
    (run / RESULT).write_text("{}")  # not a reproduce result: refused with its path, not a traceback
    assert main(["report", str(tmp_path), "--out", str(tmp_path / "rep")]) == 2
    assert f"{run / RESULT}: not a result of qcsane reproduce (KeyError" in capsys.readouterr().err
    (run / RESULT).write_text(good)
    rows[1]["loss_q"] = recorded
    write_csv(run / rundir.METRICS, rows)
    # --keep: the retrained run stays, models and snapshots with it, and they are the run's own; a kept retrain of
    # fewer epochs (or one cut short) is continued from its checkpoint, to the same models as one retrain
    kept = tmp_path / "kept"
    assert main(["reproduce", str(run), "--epochs", "1", "--keep", str(kept), "--snapshots"]) == 0
    assert "reproduced bit for bit at" in (out := capsys.readouterr().out) and f"is in {kept.resolve()}" in out
    first = (kept / "models" / "model_000000100.pt").stat().st_mtime_ns
    assert main(["reproduce", str(run), "--epochs", "2", "--keep", str(kept), "--snapshots"]) == 0
    assert (kept / "models" / "model_000000100.pt").stat().st_mtime_ns == first  # continued, not retrained
    assert (
        "reproduced bit for bit at" in capsys.readouterr().out and json.loads((run / RESULT).read_text())["rows"] == 2
    )
    assert sorted(p.name for p in (kept / "models").iterdir()) == ["model_000000100.pt", "model_000000200.pt"]
    assert _params(kept / rundir.MODEL_BEST) == _params(run / rundir.MODEL_BEST)
    assert main(["reproduce", str(run), "--epochs", "1", "--keep", str(kept)]) == 2  # never back
    assert "its retrain of this run has 200 steps, more than the 100 asked" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    assert main(["reproduce", str(run), "--keep", str(other)]) == 2  # another folder is never touched
    assert "holds no retrain of this run" in capsys.readouterr().err and (other / "notes.txt").read_text() == "mine"
    assert main(["reproduce", str(run), "--epochs", "2", "--keep", str(run)]) == 2
    assert "is the run itself" in capsys.readouterr().err
    early = tmp_path / "early"  # a retrain of this run stopped before its first checkpoint: trained anew
    early.mkdir()
    shutil.copy(kept / rundir.CONFIG, early / rundir.CONFIG)
    assert main(["reproduce", str(run), "--keep", str(early)]) == 0
    assert "reproduced bit for bit at" in capsys.readouterr().out
    assert main(["reproduce", str(run), str(run), "--keep", str(tmp_path / "k2")]) == 2
    assert main(["reproduce", str(run), "--snapshots"]) == 2
    assert "only with --keep" in capsys.readouterr().err
    assert main(["reproduce", str(run), "--epochs", "3"]) == 2  # the run has two epochs
    assert "has 2 epoch(s) in metrics.csv" in capsys.readouterr().err
    info = json.loads((run / rundir.CONFIG).read_text())
    info["config"]["fast_mode"] = True  # a field this code does not know
    (run / rundir.CONFIG).write_text(json.dumps(info))
    assert main(["reproduce", str(run)]) == 2
    err = capsys.readouterr().err
    assert "the current code cannot read" in err and "fast_mode" in err
    assert main(["reproduce", str(tmp_path)]) == 2
    assert "is not a run directory" in capsys.readouterr().err


def _params(path: Path) -> dict[str, list[float]]:
    """A saved model's parameters and buffers, as lists (equal means bit for bit)."""
    from qcsane.model import Model

    state = Model.load(path).model_state()
    return {f"{part}.{k}": v.flatten().tolist() for part in ("actor", "critic") for k, v in state[part].items()}


def test_the_commit_is_read_once_per_process(monkeypatch) -> None:
    # a long process (an attack grid, a reproduce of many runs) records the code it loaded, not a later commit
    from qcsane import files

    first = files.git_commit()

    def moved(*args, **kwargs):
        raise AssertionError("git asked again")

    monkeypatch.setattr(files.subprocess, "run", moved)
    assert files.git_commit() == first
