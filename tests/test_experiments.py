"""The provenance scripts of experiments/ answer their question on a run (they run on other commits' code, so
they are scripts, not CLI commands): retrain_first_epoch.py and trace_updates.py; and the result pages' table
scripts print what the files hold."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from qcsane.cli import main
from qcsane.files import read_csv, write_csv
from tests.test_cli import TRAIN

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str, *argv: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    return subprocess.run(
        [sys.executable, str(ROOT / "experiments" / name), *argv], capture_output=True, text=True, env=env, timeout=600
    )


@pytest.mark.slow
def test_first_epoch_retrain_and_update_traces_find_where_trainings_part(tmp_path) -> None:
    run = tmp_path / "run"
    train = [*TRAIN, "--out", str(run)]
    train[train.index("popsan")] = "qc-sane"  # three agents: a trace names which one parts
    assert main(train) == 0
    done = _script("retrain_first_epoch.py", str(run))
    assert done.returncode == 0 and "columns compared; bit for bit" in done.stdout, done.stderr

    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    for out in (a, b):
        traced = _script("trace_updates.py", str(run), str(out))
        assert traced.returncode == 0 and "50 updates traced" in traced.stdout, traced.stderr
    same = _script("trace_updates.py", "--compare", str(a), str(b))
    assert "parameters equal after each of the 50 updates both traced" in same.stdout
    assert "loss_pi: differs in 0 of 50 updates" in same.stdout

    trace = dict(np.load(b))
    for k in range(30, 50):  # agent 1 parts after update 30, as a rare flipped spike would make it
        trace[f"hash{k}"][1] += 1
    trace["stat12_loss_pi"] = trace["stat12_loss_pi"] + 1e-6  # a logged value summed otherwise
    np.savez(b, **trace)
    parted = _script("trace_updates.py", "--compare", str(a), str(b)).stdout
    assert "parameters equal through update 29; after update 30 they differ in agent 1\n" in parted
    assert "loss_pi: differs in 1 of 50 updates (first at update 12)" in parted

    assert _script("trace_updates.py", str(tmp_path), str(a)).returncode != 0  # not a run: the usage
    missing = _script("trace_updates.py", "--compare", str(a), str(tmp_path / "none.npz"))
    assert missing.returncode == 2 and missing.stderr.strip() == f"no trace at {tmp_path / 'none.npz'}"


def _grid(run: Path, clean: float, attacked: dict[str, float], whole: bool = True) -> None:
    def cell(method: str, mean: float) -> dict:
        eps = 0.0 if method == "clean" else 0.15
        return {"method": method, "eps": eps, "mean_return": mean, "std_return": 1.0, "passes_per_action": 80}

    run.mkdir(parents=True)
    cells = [cell("clean", clean)] + [cell(m, v) for m, v in attacked.items()]
    cells.append({**cell("mad", 1.0), "eps": 0.075})  # another eps: not in the table of the largest
    (run / "attack.json").write_text(json.dumps({"cells": cells, **({"strongest": []} if whole else {})}))


@pytest.mark.slow  # 12 s: the attack study of two trained models
def test_attack_tables_bold_the_strongest_attack_and_name_the_median_model(tmp_path) -> None:
    root = tmp_path / "Env-v0"
    for seed, critic in enumerate([300.0, 100.0, 200.0, 400.0]):
        _grid(root / "a" / f"seed{seed}", 1000.0, {"random": 950.0, "mad": 500.0, "critic": critic})
    _grid(root / "b" / "seed0", 800.0, {"random": 700.0, "mad": 600.0})
    _grid(root / "b" / "seed1", 800.0, {"random": 10.0}, whole=False)  # interrupted: left out, named

    cells = _script("attack_tables.py", "cells", str(root), "0", "a", "b")
    assert cells.returncode == 0, cells.stderr
    rows = {line.split(" | ")[0]: line for line in cells.stdout.splitlines()}
    assert "**300.0 ± 1.0** | 30%" in rows["| critic (80)"] and "| — | — |" in rows["| critic (80)"]
    assert "500.0 ± 1.0 | 50%" in rows["| mad (80)"] and "**600.0 ± 1.0** | 75%" in rows["| mad (80)"]

    table = _script("attack_tables.py", "strongest", str(root), "a", "b")
    assert table.returncode == 0, table.stderr
    a, b = (line for line in table.stdout.splitlines() if line.startswith(("| a ", "| b ")))
    assert "100.0 (10%, critic)" in a and a.endswith("| 250.0 (seed 2 and seed 0, of 4) |")  # the report's median
    assert b.endswith("| 600.0 (seed 0, of 1) |") and "| — |" in b
    assert f"left out: {root / 'b' / 'seed1' / 'attack.json'} is an unfinished grid (3 cells)" in table.stderr

    assert _script("attack_tables.py", "cells", str(root), "7", "a").returncode != 0  # no such seed: says so
    for argv in (("cells", str(root), "one", "a"), ("strongest", str(tmp_path), "a")):  # not a seed, no grids
        refused = _script("attack_tables.py", *argv)
        assert refused.returncode == 1 and "Traceback" not in refused.stderr and refused.stderr.strip()


def test_the_seed_tables_print_the_held_out_and_published_returns_of_the_files() -> None:
    """docs/results/reacher.md's tables: every cell is its run's metrics.csv value, at the decimals asked for."""
    env_dir = ROOT / "docs" / "results" / "reacher" / "Reacher-v4"
    done = _script("seed_tables.py", "--decimals=2", str(env_dir), "0", "qc-sane", "sac")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0] == "| step | qc-sane | sac |" and len(lines) == 2 + 5 + 1
    rows = {v: read_csv(env_dir / v / "seed0" / "metrics.csv") for v in ("qc-sane", "sac")}
    for k, line in enumerate(lines[2:7]):
        cells = [
            f"{float(rows[v][k]['eval_return_heldout']):,.2f} ({float(rows[v][k]['eval_return_selected']):,.2f})"
            for v in ("qc-sane", "sac")
        ]
        assert line == f"| {int(rows['sac'][k]['step']):,} | " + " | ".join(cells) + " |"
    assert _script("seed_tables.py", str(env_dir), "9").returncode != 0  # no run of that seed


def test_the_energy_table_prints_each_runs_figures_and_the_median_over_seeds(tmp_path) -> None:
    def report(rate: float, sops: float, ratio: float, with_reads: float, ret: float) -> dict:
        layers = [{"name": n, "firing_rate": rate} for n in ("encoder", "hidden0", "output")]
        totals = {"sops_per_action": sops, "mlp_macs_per_action": 100.0, "ratio": ratio}
        totals["ratios_with_memory"] = {"mlp_with_neurons": with_reads}
        return {"layers": layers, "totals": totals, "episodes": {"returns": [ret, ret + 2]}}

    runs = [(0.1, 50.0, 3.0, 1.5, -5.0), (0.3, 150.0, 1.0, 0.5, -7.0), (0.2, 90.0, 2.0, 1.0, -1.0)]
    for seed, args in enumerate(runs):
        (tmp_path / "popsan" / f"seed{seed}").mkdir(parents=True)
        (tmp_path / "popsan" / f"seed{seed}" / "energy.json").write_text(json.dumps(report(*args)))
    done = _script("energy_table.py", str(tmp_path), "popsan", "qc-sane")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("| run | rate encoder | rate hidden0 | rate output | SOPs / MLP MAC |")
    assert lines[2] == "| popsan seed0 | 0.100 | 0.100 | 0.100 | 0.500 | 3.000 | 1.500 | -4.000 |"
    assert lines[-1] == "| **popsan, median of 3** | 0.200 | 0.200 | 0.200 | 0.900 | 2.000 | 1.000 | -4.000 |"
    assert _script("energy_table.py", str(tmp_path), "sac").returncode != 0  # nothing to print


def test_the_prefix_comparison_says_which_longer_runs_begin_as_the_shorter_ones(tmp_path) -> None:
    def run(folder: Path, returns: list[float], time_s: float) -> None:
        folder.mkdir(parents=True)
        (folder / "config.json").write_text(json.dumps({"hardware": {"cpu": "AMD EPYC", "flags": ["avx2"]}}))
        rows = [
            {"step": 10 * (i + 1), "time_s": time_s * (i + 1), "eval_return_heldout": r, "loss_q": r / 7}
            for i, r in enumerate(returns)
        ]
        write_csv(folder / "metrics.csv", rows)

    long, short = tmp_path / "long", tmp_path / "short"
    run(long / "E" / "a" / "seed0", [1.0, 2.5, 9.0], 3.0)  # the wall clock differs: not compared
    run(short / "E" / "a" / "seed0", [1.0, 2.5], 5.0)
    run(long / "E" / "b" / "seed0", [1.0, 2.0, 9.0], 3.0)
    run(short / "E" / "b" / "seed0", [1.0, 2.5], 3.0)
    run(short / "E" / "c" / "seed0", [4.0], 3.0)
    done = _script("prefix_compare.py", str(long), str(short))
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    kind = "AMD EPYC (avx2) / AMD EPYC (avx2)"
    assert lines[2] == f"| E/a/seed0 | 2 | 3 | bit for bit | — | 2.5 (2.5) at 20 | {kind} |"
    assert lines[3] == f"| E/b/seed0 | 2 | 3 | differs | step 20, eval_return_heldout | 2.0 (2.5) at 20 | {kind} |"
    assert lines[-1] == "only in the short root: E/c/seed0"
