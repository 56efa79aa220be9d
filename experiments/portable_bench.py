"""Update speed in portable mode against the default, side by side: `qcsane bench` (one update of the default
configuration at HalfCheetah's sizes, obs 17 and act 6: bench's default; fp32, one thread) in a fresh process
per measurement, alternating a default process and one started with portable mode's pins (qcsane.portable),
ROUNDS times; prints every measurement and the ratio of the medians. One process each: the pins must be set
before torch loads.
    python experiments/portable_bench.py [ROUNDS] [BACKEND ...]   (default 3 rounds, stacked)
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys

from qcsane import portable


def bench(pinned: bool, backend: str) -> float:
    env = portable.environment() if pinned else {k: v for k, v in os.environ.items() if k not in portable.PINS}
    cmd = [sys.executable, "-m", "qcsane", "bench", "--backends", backend, "--skip-reference", "--threads", "1"]
    done = subprocess.run([*cmd, "--json"], capture_output=True, text=True, env=env, check=True)
    return float(json.loads(done.stdout.strip().splitlines()[-1])["variants_ms_per_update"][f"{backend}/fp32"])


def main() -> None:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 3
    for backend in sys.argv[2:] or ["stacked"]:
        times: dict[bool, list[float]] = {False: [], True: []}
        for _ in range(rounds):
            for pinned in (False, True):
                times[pinned].append(bench(pinned, backend))
        base, pin = statistics.median(times[False]), statistics.median(times[True])
        print(f"{backend}: default {times[False]} ms, portable {times[True]} ms; portable / default {pin / base:.2f}")


if __name__ == "__main__":
    main()
