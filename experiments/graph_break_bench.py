"""What graph breaks inside the actor cost the compiled update: Mode.active as it is, against 8b77cc0's form.

Usage: python experiments/graph_break_bench.py [ROUNDS]

8b77cc0's ``Mode.active`` read the plain scope's ContextVar on every actor pass, which dynamo
cannot trace: each pass broke the compiled update (docs/speed.md, "Whole means whole"). This
measures both forms side by side in one process, alternated ROUNDS times (default 2): for each,
dynamo is reset, a QC_SANE model at HalfCheetah-v5's sizes (batch 256, one thread) is built on
``compiled-update``, 3 updates warm it up (the first compiles), and the median of 40 more is
printed, with the number of graph breaks dynamo reports for one update.
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
import time

import numpy as np
import torch

import qcsane.fast.mode as mode
from qcsane import QCSANE, Config, Runtime


def broken_active(self: mode.Mode) -> mode.Mode:
    """8b77cc0's Mode.active: the ContextVar read comes first, also while compiling."""
    if mode._PLAIN.get():
        return mode.EAGER
    if self.compiled and not (torch.is_grad_enabled() or mode._IN_UPDATE.get()):
        return dataclasses.replace(self, compiled=False)
    return self


def batch(g: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "obs": g.standard_normal((256, 17)).astype(np.float32),
        "act": g.uniform(-1, 1, (256, 6)).astype(np.float32),
        "rew": g.standard_normal(256).astype(np.float32),
        "next_obs": g.standard_normal((256, 17)).astype(np.float32),
        "done": np.zeros(256, np.float32),
    }


def main(rounds: int) -> None:
    torch.set_num_threads(1)
    forms = {"as it is": mode.Mode.active, "8b77cc0's": broken_active}
    g = np.random.default_rng(0)
    found: dict[str, list[float]] = {name: [] for name in forms}
    for _ in range(rounds):
        for name, active in forms.items():
            torch._dynamo.reset()
            mode.Mode.active = active  # type: ignore[method-assign]
            model = QCSANE("HalfCheetah-v5", Config.preset("qc-sane"), Runtime("cpu", "compiled-update", threads=1))
            for _ in range(3):
                model.update(batch(g))
            times = []
            for _ in range(40):
                b = batch(g)
                began = time.perf_counter()
                model.update(b)
                times.append(time.perf_counter() - began)
            breaks = torch._dynamo.explain(model.update_step)(
                model.batch_to_tensors(batch(g)), model.draw_noise(256)
            ).graph_break_count
            found[name].append(statistics.median(times) * 1e3)
            print(f"Mode.active {name}: {found[name][-1]:.1f} ms per update (median of 40), {breaks} graph breaks")
    mode.Mode.active = forms["as it is"]  # type: ignore[method-assign]
    print({name: [round(ms, 1) for ms in values] for name, values in found.items()})


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
