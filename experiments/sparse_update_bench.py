"""What the firing penalty costs an update: QC_SANE at HalfCheetah-v5's sizes, off against 'rate' and 'sops'.

Usage: python experiments/sparse_update_bench.py [BACKEND ...]   (default: stacked compiled-update)

Per backend, three models from the same seed (penalty off, 'rate', 'sops'; batch 256, one thread, fp32)
are timed in one process, in alternating blocks (qcsane.bench.time_interleaved): the median seconds of
one update each, and the ratio to off. The penalty adds one mean per population in the forward and one
broadcast addition per layer in the backward; off takes the same path as before the option existed.
"""

from __future__ import annotations

import sys

import torch

from qcsane import QCSANE, Config, Runtime
from qcsane.bench import random_batch, time_interleaved
from qcsane.envs import SpaceSpec

HALFCHEETAH = SpaceSpec("HalfCheetah-v5", 17, 6, (-1.0,) * 6, (1.0,) * 6)
PENALTIES = {
    "off": {},
    "rate": dict(firing_penalty="rate", firing_weight=10.0),
    "sops": dict(firing_penalty="sops", firing_weight=10.0),
}


def main(backends: list[str]) -> None:
    torch.set_num_threads(1)
    batch = random_batch(HALFCHEETAH, 256, seed=0)
    print(f"torch {torch.__version__}, 1 thread, QC_SANE (3 agents), HalfCheetah-v5 sizes, batch 256, fp32")
    for backend in backends:
        models = {
            name: QCSANE(HALFCHEETAH, Config(**penalty), Runtime("cpu", backend)) for name, penalty in PENALTIES.items()
        }
        fns = {name: (lambda m=m: m.update(batch), 5) for name, m in models.items()}
        times = time_interleaved(fns, torch.device("cpu"), repeats=7, warmup=3)
        row = ", ".join(f"{name} {1e3 * t:.1f} ms ({t / times['off']:.3f}x)" for name, t in times.items())
        print(f"{backend}: {row}")


if __name__ == "__main__":
    main(sys.argv[1:] or ["stacked", "compiled-update"])
