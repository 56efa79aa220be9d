"""Reproducible on every CPU kind: each run records its kernels' instruction sets, portable mode pins them,
``reproduce`` tells hardware from code, and the faults found on the way end in one line or an exact recovery."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from qcsane import hardware, portable, rundir
from qcsane.cli import main
from qcsane.errors import ConfigError, TrainingError
from qcsane.files import read_csv
from tests.test_cli import TRAIN

ROOT = Path(__file__).resolve().parents[1]


def test_a_runs_config_names_its_cpu_and_the_kernels_instruction_sets(tmp_path) -> None:
    run = tmp_path / "run"
    assert main([*TRAIN, "--out", str(run), "--no-progress"]) == 0
    recorded = json.loads((run / rundir.CONFIG).read_text())["hardware"]
    here = hardware.identity()
    assert recorded["cpu"] == here["cpu"] and recorded["isa"]["aten"] == torch.backends.cpu.get_cpu_capability()
    assert recorded["isa"]["onednn"] and recorded["isa"]["mkl"] and recorded["threads"] == 1
    assert recorded["libraries"]["torch"] == torch.__version__ and "mkl" in recorded["libraries"]
    assert hardware.kernel_differences(recorded, {**here, "threads": 1}) == []
    other = {**recorded, "isa": {**recorded["isa"], "aten": "AVX2" if recorded["isa"]["aten"] != "AVX2" else "AVX512"}}
    assert hardware.kernel_differences(other, recorded)[0].startswith("isa.aten: ")
    assert hardware.kernel_differences(None, recorded) == ["hardware unrecorded"]


def test_reproduce_says_the_hardware_differs_and_gives_a_verdict_when_nothing_compares(tmp_path, capsys) -> None:
    from qcsane.files import write_csv

    runs = tmp_path / "Pendulum" / "popsan"
    for seed in (0, 1):
        argv = [*TRAIN, "--out", str(runs / f"seed{seed}"), "--no-progress", "--seed", str(seed)]
        assert main(argv) == 0
    run = runs / "seed0"
    info = json.loads((run / rundir.CONFIG).read_text())
    info["hardware"]["isa"]["aten"] = "AVX2" if info["hardware"]["isa"]["aten"] != "AVX2" else "AVX512"
    (run / rundir.CONFIG).write_text(json.dumps(info))
    rows = read_csv(run / rundir.METRICS)
    rows[0]["loss_q"] = str(float(rows[0]["loss_q"]) * 1.01)  # what other kernels' rounding could have made
    write_csv(run / rundir.METRICS, rows)
    capsys.readouterr()
    assert main(["reproduce", str(run)]) == 0
    out = capsys.readouterr().out
    assert "not bit for bit at" in out and "on other hardware: isa.aten: " in out
    assert "bit-for-bit equality is not expected" in out and "not reproduced" not in out
    result = json.loads((run / "reproduce.json").read_text())
    assert result["kernels_differ"] and result["run_hardware"]["isa"]["aten"] != result["hardware"]["isa"]["aten"]
    assert result["seed_spread"]["seeds"] == 2 and "sample std of the column over the run's 2 seeds" in out
    from qcsane.studies.analysis.reproduce import summary

    assert "1 on other hardware (not expected bit for bit)" in summary([run])
    # a metrics.csv that shares no column with the retrain: a verdict, not max() of an empty sequence
    write_csv(run / rundir.METRICS, [{"step": r["step"], "time_s": r["time_s"], "mine": 1} for r in rows])
    assert main(["reproduce", str(run)]) == 0
    assert "nothing to compare at" in capsys.readouterr().out


def test_a_non_finite_action_is_caught_before_the_environment_naming_the_step(tmp_path, capsys, monkeypatch) -> None:
    from qcsane.model import Model

    real = Model.act_fast

    def broken(self, obs, deterministic):
        return np.full_like(real(self, obs, deterministic), np.nan)

    monkeypatch.setattr(Model, "act_fast", broken)
    assert main([*TRAIN, "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the policy returned a non-finite action at step 62" in err[0]  # random up to t = 60


def test_a_compiled_update_that_fails_is_retried_eagerly_only_on_restored_state(tiny_agent, monkeypatch) -> None:
    from qcsane import accelerate as acc

    model, twin = tiny_agent("qc-sane"), tiny_agent("qc-sane")  # one seed: the same initial weights
    batch, noise = model.batch_to_tensors(_batch(model)), model.draw_noise(8)
    calls: dict[str, object] = {"n": 0, "fail": {1}}

    def fake_compile(step, mode=None):
        def run(b, n):
            calls["n"] = int(calls["n"]) + 1  # type: ignore[call-overload]
            out = step(b, n)  # the program ran, changing parameters and Adam's state in place...
            if calls["n"] in calls["fail"]:  # type: ignore[operator]
                raise RuntimeError("index out of bounds in a generated kernel")  # ...then failed
            return out

        return run

    monkeypatch.setattr(acc.torch, "compile", fake_compile)
    step = acc.compile_update(model.update_step, snapshot=lambda: acc._snapshot(model))
    with pytest.warns(UserWarning, match="running it eagerly"):
        step(batch, noise)  # failed after running: the state restored, then one eager step
    twin.update_step(twin.batch_to_tensors(_batch(twin)), noise)  # one step from the same state
    for net in ("actor", "critic", "critic_target"):
        for a, b in zip(getattr(model, net).parameters(), getattr(twin, net).parameters()):
            assert torch.equal(a, b), net  # one update, not two
    # a failure after the compiled update had worked: one line, no eager retry on a partly updated state
    calls["n"], calls["fail"] = 0, {2}
    fresh = acc.compile_update(model.update_step, snapshot=lambda: acc._snapshot(model))
    fresh(batch, noise)
    with pytest.raises(TrainingError, match="failed at run time in update 2 .* not retried"):
        fresh(batch, noise)


def _batch(model) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    o, a = model.spec.obs_dim, model.spec.act_dim
    return {
        "obs": rng.normal(size=(8, o)).astype(np.float32),
        "act": rng.uniform(-1, 1, size=(8, a)).astype(np.float32),
        "rew": rng.normal(size=8).astype(np.float32),
        "next_obs": rng.normal(size=(8, o)).astype(np.float32),
        "done": np.zeros(8, dtype=np.float32),
    }


def _train(out: Path, env: dict[str, str], *flags: str) -> list[dict[str, str]]:
    argv = [*TRAIN, "--out", str(out), "--no-progress", "--no-tensorboard", *flags]
    done = subprocess.run([sys.executable, "-m", "qcsane", *argv], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    return [{k: v for k, v in r.items() if k not in ("time_s", "fps")} for r in read_csv(out / rundir.METRICS)]


@pytest.mark.slow
def test_portable_mode_trains_alike_under_the_default_isa_and_under_an_avx2_pin(tmp_path) -> None:
    clean = {k: v for k, v in os.environ.items() if k not in portable.PINS and k != portable.FLAG}
    clean["PYTHONPATH"] = str(ROOT / "src")
    pinned = portable.environment(clean)  # as a machine whose best is AVX2 runs it, or a shell that pinned it
    a = _train(tmp_path / "a", clean, "--portable")
    b = _train(tmp_path / "b", pinned, "--portable")
    assert a == b  # bit for bit
    recorded = json.loads((tmp_path / "a" / rundir.CONFIG).read_text())
    assert recorded["runtime"]["portable"] and recorded["hardware"]["isa"]["aten"] == "AVX2"
    assert recorded["hardware"]["pins"][portable.FLAG] == "1" and recorded["hardware"]["isa"]["onednn"] == "avx2"
    default = _train(tmp_path / "c", clean)
    assert json.loads((tmp_path / "c" / rundir.CONFIG).read_text())["hardware"]["isa"]["aten"] == (
        torch.backends.cpu.get_cpu_capability()
    )
    del default  # it may or may not equal the portable run here: that depends on the CPU (docs/speed.md)


def test_portable_mode_refuses_a_process_whose_torch_loaded_unpinned(monkeypatch) -> None:
    from qcsane.runtime import Runtime

    for key in (*portable.PINS, portable.FLAG):
        monkeypatch.delenv(key, raising=False)
    with pytest.raises(ConfigError, match="portable mode must be chosen before torch loads"):
        portable.enter()
    with pytest.raises(ConfigError, match="needs its pins in the environment before torch loads"):
        portable.apply()
    with pytest.raises(ConfigError, match="portable must be true or false"):
        Runtime(portable="yes")  # type: ignore[arg-type]
