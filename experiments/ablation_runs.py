"""The per-run tables of docs/results/ablation.md and halfcheetah.md: each run's returns and last-epoch diagnostics.

Usage: python experiments/ablation_runs.py SWEEP_DIR
Prints one Markdown row per run (every run ``qcsane report`` finds under SWEEP_DIR, in path
order): the held-out return (final and best epoch), the best model's evaluate mean, the
published metric's mean excess over the held-out one, the mean over the last 3 epochs of
log pi, critic bias, dQ/da norm and agent diversity, the last alpha and the training time.
"""

from __future__ import annotations

import json
import math
import sys

from qcsane.studies.analysis.aggregate import HELDOUT, PUBLISHED, Run, find_runs

HEADER = (
    "| variant | seed | held-out return, final | best epoch | evaluate (best model, 10 ep.) "
    "| published − held-out (mean over epochs) | mean log pi (last 3 epochs) | critic bias (last 3) "
    "| dQ/da norm (last 3) | agent diversity (last 3) | alpha (last) | training minutes |"
)
LAST = 3


def _column(run: Run, key: str) -> list[float]:
    return [float(r[key]) for r in run.rows if isinstance(r.get(key), float) and not math.isnan(r[key])]


def _last(run: Run, key: str) -> float:
    values = _column(run, key)[-LAST:]
    return sum(values) / len(values) if values else math.nan


def _signed(value: float, digits: int) -> str:
    return f"{value:.{digits}f}".replace("-", "−")  # typographic minus, as the rest of the page


def row(run: Run) -> str:
    held, published = _column(run, HELDOUT), _column(run, PUBLISHED)
    evaluate = run.path / "evaluate.json"
    if evaluate.exists():
        ev = json.loads(evaluate.read_text())
        evaluated = f"{ev['mean'][ev['selected']]:.1f}"
    else:
        evaluated = "—"
    agents = int(json.loads((run.path / "config.json").read_text())["config"]["n_agents"])
    diversity = _signed(_last(run, "agent_diversity"), 2) if agents > 1 else "(n = 1)"
    gap = sum(p - h for p, h in zip(published, held)) / len(held)
    alpha = _column(run, "alpha")
    cells = [
        run.group,
        str(run.seed),
        _signed(held[-1], 1),
        _signed(max(held), 1),
        evaluated,
        _signed(gap, 1),
        _signed(_last(run, "logp"), 2),
        _signed(_last(run, "critic_bias"), 1),
        _signed(_last(run, "dq_da_norm"), 2),
        diversity,
        _signed(alpha[-1] if alpha else math.nan, 3),
        f"{_column(run, 'time_s')[-1] / 60:.0f}",
    ]
    return "| " + " | ".join(cells) + " |"


def main(sweep: str) -> None:
    print(HEADER)
    print("|" + "---|" * HEADER.count(" | ") + "---|")
    for run in find_runs(sweep):
        print(row(run))


if __name__ == "__main__":
    main(*sys.argv[1:2])
