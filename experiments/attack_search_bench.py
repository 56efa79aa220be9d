#!/usr/bin/env python
"""The field protocol's attacks (eps 0.15; PGD 20 steps x 4 restarts; random search 80 candidates; SPSA 20 steps
of 80 probe pairs) on a trained model, 20 episodes attacked together, each search in both forms side by side:
``plain`` (one candidate per pass of the network) and ``batched`` (every candidate of a step in one pass).

Usage: python experiments/attack_search_bench.py [MODEL] [STEPS] (default: the HalfCheetah study's QC_SANE seed 0,
episodes of 20 steps). Prints, per method, the time per attacked state both ways and whether the 20 returns
are the same.
"""

import os
import sys
import time

import torch

from qcsane.model import Model
from qcsane.studies.attacks import methods as attacks

MODEL = "runs/halfcheetah/HalfCheetah-v5/qc-sane/seed0/model_best.pt"


def main() -> None:
    torch.set_num_threads(1)
    model = Model.load(sys.argv[1] if len(sys.argv) > 1 else MODEL, device="cpu")
    steps = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    model.config = model.config.replace(max_ep_len=steps)
    settings = attacks.AttackSettings(steps=20, restarts=4, samples=80)
    print(f"{'method':8} {'plain ms/state':>15} {'batched ms/state':>17} {'speed-up':>9}  returns equal")
    for method in ("mad", "critic", "rs", "spsa"):
        seconds, returns = {}, {}
        for form in ("plain", "batched"):
            os.environ["QCSANE_ATTACK_SEARCH"] = form
            start = time.perf_counter()
            cell = attacks.attack_cell(model, model.env_id, method, 0.15, 20, 0, model.selected, settings)
            seconds[form], returns[form] = (time.perf_counter() - start) / (20 * steps), cell["returns"]
        plain, batched = seconds["plain"], seconds["batched"]
        same = returns["plain"] == returns["batched"]
        print(f"{method:8} {plain * 1e3:15.1f} {batched * 1e3:17.1f} {plain / batched:8.1f}x  {same}", flush=True)


if __name__ == "__main__":
    main()
