#!/usr/bin/env python
"""The field protocol's MAD attack (PGD 20 steps x 4 restarts, eps 0.15) on a trained model, episodes of 50 steps:
20 episodes attacked together (one batched pass per step) against 4 of them attacked one state at a time.

Usage: python experiments/attack_batch_bench.py [MODEL] (default: the HalfCheetah study's QC_SANE, seed 0).
Prints the time per attacked state both ways and the first four episodes' returns both ways (equal: each
episode draws from its own stream, batched or not).
"""

import sys
import time

import torch

from qcsane.model import Model
from qcsane.studies.attacks import methods as attacks

MODEL = "runs/halfcheetah/HalfCheetah-v5/qc-sane/seed0/model_best.pt"


def main() -> None:
    torch.set_num_threads(1)
    model = Model.load(sys.argv[1] if len(sys.argv) > 1 else MODEL, device="cpu")
    model.config = model.config.replace(max_ep_len=50)
    settings = attacks.AttackSettings(steps=20, restarts=4, samples=80)
    start = time.perf_counter()
    together = attacks.attack_cell(model, model.env_id, "mad", 0.15, 20, 0, model.selected, settings)
    batched = (time.perf_counter() - start) / 1000
    print(f"20 episodes together: {batched * 1e3:.1f} ms per attacked state", flush=True)
    call = attacks.Attacker.batch
    attacks.Attacker.__call__ = lambda self, z, rng: call(self, z[None], [rng])[0]  # type: ignore[method-assign]
    del attacks.Attacker.batch  # run_episodes then corrupts one row at a time
    start = time.perf_counter()
    alone = attacks.attack_cell(model, model.env_id, "mad", 0.15, 4, 0, model.selected, settings)
    single = (time.perf_counter() - start) / 200
    print(f"one state at a time: {single * 1e3:.1f} ms per attacked state ({single / batched:.1f}x)")
    print("returns of episodes 0-3:", together["returns"][:4], alone["returns"])


if __name__ == "__main__":
    main()
