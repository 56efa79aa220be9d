"""Time the sequential definition of the robustness grid (one episode at a time) on a sample.

Usage: python experiments/sequential_estimate.py RUN_DIR [EPISODES]
Prints steps/s of the sequential loop, and the estimate for the full default grid, using
the step count that `qcsane robustness` recorded in RUN_DIR/robustness.json.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

from qcsane import QCSANE
from qcsane.evaluation import run_episodes_sequential
from qcsane.studies.paper import robustness as rb


def main(run: str, count: int = 20) -> None:
    torch.set_num_threads(1)
    agent = QCSANE.load(Path(run) / "model_best.pt", device="cpu")
    cells = rb.grid_cells(list(range(agent.spec.obs_dim)), rb.DEFAULT_SIGMAS, 10, 5)
    step = max(1, len(cells) // count)
    episodes = [rb.cell_episode(c, agent.selected, "raw") for c in cells[::step][:count]]
    start = time.perf_counter()
    _, lengths = run_episodes_sequential(agent, agent.env_id, episodes, agent.config.max_ep_len)
    seconds = time.perf_counter() - start
    rate = lengths.sum() / seconds
    meta_file = Path(run) / "robustness.json"
    print(f"sequential: {len(episodes)} episodes, {lengths.sum()} steps in {seconds:.1f} s = {rate:.0f} steps/s")
    if meta_file.exists():
        meta = json.loads(meta_file.read_text())
        est = meta["steps"] / rate
        print(
            f"grid of {meta['episodes']} episodes, {meta['steps']} steps: batched {meta['seconds']:.0f} s; "
            f"sequential estimate {est:.0f} s ({est / 60:.1f} min, one core); "
            f"worst case {len(cells)} x 1000 steps: {len(cells) * 1000 / rate / 60:.0f} min sequential"
        )


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 20)
