"""Which agent acted where: the states a run visited, embedded in 2-D, coloured by the acting agent.

The published repository shows a t-SNE of the visited states coloured by the agent that
acted. A run's replay buffer (in its last checkpoint) holds the visited states in order;
the acting agent of each step follows from ``metrics.csv``: random actions up to
``start_steps``, then in epoch k the agent selected after epoch k-1 (agent 0 before the
first test). If the ensemble's agents specialise by region of state space, their colours
form separate clusters; if they do not, the colours mix.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from qcsane.errors import StudyError
from qcsane.files import atomic_write, read_csv
from qcsane.rundir.layout import CONFIG, METRICS

RANDOM = -1  # the "agent" of the random warm-up steps
METHODS = ("tsne", "pca")


def visited_states(run: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """(states [N, obs], step of each, acting agent of each (-1: random), config) of a run's buffer."""
    from qcsane import rundir

    run = Path(run)
    where = rundir.latest(run)
    if where is None:
        raise StudyError(f"{run} has no checkpoint (has it finished an epoch?)")
    config = json.loads((run / CONFIG).read_text())["config"]
    with np.load(where.buffer) as data:
        obs, ptr, capacity = data["obs"], int(data["ptr"]), int(data["capacity"])
    total = where.step
    if len(obs) < capacity:
        steps = np.arange(len(obs))
    else:  # wrapped: the oldest transition sits at ptr
        steps = total - capacity + (np.arange(capacity) - ptr) % capacity
    rows = read_csv(run / METRICS)
    selected = [int(float(r["selected_agent"])) for r in rows]
    spe = int(config["steps_per_epoch"])
    epoch = steps // spe
    acting = np.array([selected[e - 1] if 0 < e <= len(selected) else 0 for e in epoch])
    acting[steps < int(config["start_steps"])] = RANDOM
    return obs, steps, acting, config


def embed(states: np.ndarray, method: str = "tsne", seed: int = 0) -> np.ndarray:
    """2-D embedding of z-scored states: scikit-learn's t-SNE, or PCA (NumPy SVD, fast)."""
    if method not in METHODS:
        raise StudyError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    x = (states - states.mean(0)) / (states.std(0) + 1e-8)
    if method == "pca":
        _, _, vt = np.linalg.svd(x, full_matrices=False)
        return x @ vt[:2].T
    try:
        from sklearn.manifold import TSNE
    except ImportError as exc:
        raise StudyError('t-SNE needs scikit-learn: pip install "qcsane[analysis]" (or choose the method pca)') from exc
    return TSNE(n_components=2, init="pca", perplexity=min(30.0, len(x) / 4), random_state=seed).fit_transform(x)


def plot_agents(run: str | Path, out: str | Path, method: str = "tsne", max_points: int = 3000, seed: int = 0) -> dict:
    """Write the embedding of (a random subset of) the visited states; returns counts per acting agent."""
    from qcsane.studies.figures.plots import _pyplot

    states, steps, acting, config = visited_states(run)
    rng = np.random.default_rng(seed)
    keep = np.sort(rng.choice(len(states), size=min(max_points, len(states)), replace=False))
    points = embed(states[keep], method, seed)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 5.2), constrained_layout=True)
    counts = {}
    for agent in sorted(set(acting[keep].tolist())):
        mask = acting[keep] == agent
        label = "random warm-up" if agent == RANDOM else f"agent {agent}"
        counts[label] = int(mask.sum())
        ax.scatter(points[mask, 0], points[mask, 1], s=4, alpha=0.6, label=f"{label} ({mask.sum()} states)")
    name = "t-SNE" if method == "tsne" else "PCA"
    ax.set_xlabel(f"{name} 1 (of z-scored states)")
    ax.set_ylabel(f"{name} 2")
    where = "/".join(Path(run).resolve().parts[-3:])
    ax.set_title(f"{where}: visited states by acting agent ({len(keep)} of {len(states)})", fontsize=10)
    ax.legend(fontsize=8, markerscale=3)
    path = atomic_write(Path(out), lambda fh: fig.savefig(fh, format="png", dpi=130))
    plt.close(fig)
    return {"path": path, "counts": counts, "n_agents": int(config["n_agents"])}
