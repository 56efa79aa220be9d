#!/usr/bin/env python
"""How long a local sweep of short trials takes when each worker is forked from a server that imported
torch once (the default) against each worker started as a new interpreter (``QCSANE_SWEEP_START=spawn``).

Usage: python experiments/sweep_start_bench.py [TRIALS] [REPEATS] (default 6 trials, 3 repeats). Each repeat
runs the same sweep of TRIALS trials (SAC on halfcheetah.yaml's smoke form, one worker) both ways,
alternating, into fresh folders; it prints the wall time of each and the median per trial.
"""

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

SMOKE = Path(__file__).parent / "halfcheetah.yaml"
"""The trials: this spec's smoke form (HalfCheetah-v5, 400 steps, hidden 16x16), SAC, one per seed."""


def run(method: str, trials: int, folder: Path) -> float:
    smoke = {"out": "out", "grid": {"seed": list(range(trials)), "variant": ["sac"]}}
    spec = {"extends": str(SMOKE.resolve()), "smoke": smoke}  # the spec loader's own merge of the smoke form
    (folder / "sweep.yaml").write_text(yaml.safe_dump(spec))
    env = {**os.environ, "QCSANE_SWEEP_START": method}
    start = time.perf_counter()
    cmd = [sys.executable, "-m", "qcsane", "sweep", str(folder / "sweep.yaml"), "--smoke", "--workers", "1"]
    subprocess.run(cmd, env=env, check=True, capture_output=True)
    return time.perf_counter() - start


def main() -> None:
    trials = int(sys.argv[1]) if len(sys.argv) > 1 else 6
    repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    times: dict[str, list[float]] = {"forkserver": [], "spawn": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for method in times:
                folder = Path(tmp) / f"{method}{r}"
                folder.mkdir()
                times[method].append(run(method, trials, folder))
                print(f"{method:10s} repeat {r}: {times[method][-1]:.1f} s", flush=True)
    for method, t in times.items():
        print(f"{method:10s} median {statistics.median(t):.1f} s, {statistics.median(t) / trials:.2f} s per trial")
    print(f"spawn / forkserver: {statistics.median(times['spawn']) / statistics.median(times['forkserver']):.2f}x")


if __name__ == "__main__":
    main()
