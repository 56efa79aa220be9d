"""Figures: Fig. 5-style robustness heatmaps (annotated, one colour scale across panels)."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def heatmaps(
    panels: Sequence[tuple[str, list[int], np.ndarray]],
    sigmas: Sequence[float],
    path: str | Path,
    colorbar_label: str = "mean return",
    cmap: str = "viridis",
    fmt: str = "{:.0f}",
    noise_space: str = "raw",
    title: str = "",
) -> Path:
    """One annotated heatmap per (title, dims, [dims, sigmas] matrix), side by side, shared scale.

    ``noise_space`` says on the x axis in which units sigma is ('raw': the sensor's own units,
    added before the normaliser; 'normalized': the network's input units, after it).
    """
    from qcsane.files import atomic_write

    plt = _pyplot()
    values = np.concatenate([m.ravel() for _, _, m in panels])
    vmin, vmax = float(np.nanmin(values)), float(np.nanmax(values))
    rows = max(len(d) for _, d, _ in panels)
    fig, axes = plt.subplots(
        1,
        len(panels),
        figsize=(1.1 * len(sigmas) * len(panels) + 1.8, 0.38 * rows + 1.6),
        squeeze=False,
        constrained_layout=True,
    )
    image = None
    for ax, (panel, dims, matrix) in zip(axes[0], panels):
        image = ax.imshow(matrix, cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto")
        ax.set_xticks(range(len(sigmas)), [f"{s:g}" for s in sigmas])
        ax.set_yticks(range(len(dims)), [str(d) for d in dims])
        ax.set_xlabel(f"noise std sigma ({'raw sensor' if noise_space == 'raw' else 'normalised'} units)")
        ax.set_ylabel("state dimension")
        ax.set_title(textwrap.fill(panel, 28 * max(1, len(sigmas) // 4)), fontsize=10)
        mid = (vmin + vmax) / 2
        for i in range(matrix.shape[0]):
            for j in range(matrix.shape[1]):
                ax.text(
                    j,
                    i,
                    fmt.format(matrix[i, j]),
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="black" if matrix[i, j] > mid else "white",
                )
    fig.colorbar(image, ax=axes[0].tolist(), label=colorbar_label, shrink=0.9)
    if title:  # the figure's own title, once (a panel's is its own)
        fig.suptitle(textwrap.fill(title, int(9 * (1.1 * len(sigmas) * len(panels) + 1.8))), fontsize=11)

    def write(fh):
        fig.savefig(fh, format="png", dpi=130)

    out = atomic_write(Path(path), write)
    plt.close(fig)
    return out


def firing_rate_bars(layers: list[dict], totals: dict, spike_ts: int, title: str, path: str | Path) -> Path:
    """Firing rate of every population, its SOPs against dense MACs, and the energy per action of each side."""
    from qcsane.files import atomic_write

    plt = _pyplot()
    names = [r["name"] for r in layers]
    fig, (left, mid, right) = plt.subplots(1, 3, figsize=(13, 3.6), constrained_layout=True)
    left.bar(names, [r["firing_rate"] for r in layers], color="tab:blue")
    left.set_ylabel("firing rate (spikes / neuron / step)")
    left.set_title("firing rate per population", fontsize=10)
    x = np.arange(len(names))
    mid.bar(x - 0.2, [r["sops_per_action"] for r in layers], 0.4, label="SOPs (spiking)")
    mid.bar(x + 0.2, [spike_ts * r["dense_macs_per_step"] for r in layers], 0.4, label="MACs (run densely)")
    mid.set_xticks(x, names)
    mid.set_ylabel("operations per action")
    mid.set_yscale("log")
    mid.set_title(f"outgoing synaptic operations per action ({spike_ts} steps)", fontsize=10)
    mid.legend(fontsize=8)
    bars = {
        "spiking": totals["energy_spiking_pj"],
        "spiking\n+ neurons": totals["energy_spiking_with_neurons_pj"],
        "run densely": totals["energy_snn_dense_pj"],
        "run densely\n+ neurons": totals["energy_snn_dense_with_neurons_pj"],
        "same-size\nMLP": totals["energy_mlp_pj"],
    }
    colors = ["tab:blue", "tab:blue", "tab:orange", "tab:orange", "tab:green"]
    right.bar(list(bars), [v / 1e3 for v in bars.values()], color=colors)
    right.set_ylabel("nJ per action (arithmetic only)")
    right.set_title(f"energy per action (MLP / spiking + neurons: {totals['ratio']:.2f}x)", fontsize=10)
    right.tick_params(axis="x", labelsize=8)
    fig.suptitle(title, fontsize=11)
    out = atomic_write(Path(path), lambda fh: fig.savefig(fh, format="png", dpi=130))
    plt.close(fig)
    return out


def spike_raster(trains: list, names: list[str], title: str, path: str | Path, max_neurons: int = 64) -> Path:
    """Spikes over consecutive actions x time steps for every population (at most max_neurons rows each)."""
    from qcsane.files import atomic_write

    plt = _pyplot()
    fig, axes = plt.subplots(len(trains), 1, figsize=(9, 1.3 * len(trains) + 1), sharex=True, constrained_layout=True)
    for ax, spikes, name in zip(np.atleast_1d(axes), trains, names):
        n, T, B = spikes.shape
        grid = spikes[:max_neurons].transpose(0, 2, 1).reshape(min(n, max_neurons), B * T)  # [neurons, time]
        rows, cols = np.nonzero(grid)
        ax.scatter(cols, rows, s=1.5, marker="|", color="black")
        shown = f"first {grid.shape[0]} of {n}" if n > grid.shape[0] else f"all {n}"
        ax.set_ylabel(f"{name}\n({shown})", fontsize=8)
        ax.set_ylim(-1, grid.shape[0])
    np.atleast_1d(axes)[-1].set_xlabel("time step (spike_ts steps per action, actions in order)")
    fig.suptitle(title, fontsize=11)
    out = atomic_write(Path(path), lambda fh: fig.savefig(fh, format="png", dpi=130))
    plt.close(fig)
    return out


def curve_panels(rows: list[dict], path: str | Path, ylabel: str, title: str = "") -> str:
    """One panel per environment, one line per variant (mean over seeds) with its 95% bootstrap band.

    Writes the figure and returns its caption, which claims a band only where one is drawn
    (a group needs 3 seeds for one) and names the variants for which the metric has no value
    (they get no line). Lines have markers, so a single epoch still shows.
    """
    from qcsane.files import atomic_write

    plt = _pyplot()
    envs = list(dict.fromkeys(r["env"] for r in rows))
    fig, axes = plt.subplots(1, len(envs), figsize=(5.2 * len(envs), 3.8), squeeze=False, constrained_layout=True)
    banded, plain, undefined = [], [], []
    for ax, env in zip(axes[0], envs):
        for i, variant in enumerate(dict.fromkeys(r["variant"] for r in rows if r["env"] == env)):
            pts = [r for r in rows if r["env"] == env and r["variant"] == variant]
            steps = np.array([r["step"] for r in pts])
            mean = np.array([r["mean"] for r in pts])
            if not np.isfinite(mean).any():  # e.g. agent_diversity of a one-agent variant: no line, no legend entry
                undefined.append(variant)
                continue
            color = f"C{i % 10}"  # by position, skipped variants included: a variant keeps its colour across metrics
            label = f"{variant} (n={pts[0]['seeds']})"
            ax.plot(steps, mean, marker="o", markersize=3, color=color, label=label)
            low, high = np.array([r["ci_low"] for r in pts]), np.array([r["ci_high"] for r in pts])
            if np.isfinite(low).any():
                ax.fill_between(steps, low, high, color=color, alpha=0.2, linewidth=0)
                banded.append(variant)
            else:
                plain.append(variant)
        ax.set_title(env, fontsize=10)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(textwrap.fill(ylabel, 40))  # a long metric label would be cut at the figure's edge
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    caption = "mean over seeds"
    if banded:
        caption += "; band: 95% bootstrap interval of the mean"
        if plain:
            caption += f" (none for {', '.join(dict.fromkeys(plain))}: fewer than 3 seeds)"
    elif plain:
        caption += " (no interval: fewer than 3 seeds)"
    if undefined:
        caption += f"; not defined for {', '.join(dict.fromkeys(undefined))} (no value in any run)"
    fig.suptitle(textwrap.fill(title or caption, 55 * len(envs)), fontsize=10)  # wrapped: one line overflowed
    atomic_write(Path(path), lambda fh: fig.savefig(fh, format="png", dpi=130))
    plt.close(fig)
    return caption


def return_lines(
    rows: list[dict],
    group: str,
    x: str,
    xlabel: str,
    title: str,
    path: str | Path,
    ylabel: str = "mean return (+- std over episodes)",
    neutral: dict[str, float] | None = None,
) -> Path:
    """Mean return (+- std over episodes) against ``x`` for each ``group`` (attacks by eps, shifts by factor).

    The row whose group is 'clean' is drawn as a dashed line: the return without attack or shift.
    ``neutral`` maps a group to the x at which it equals the clean run (a field scaled by 1, action
    noise of std 0): its line passes through the clean point there instead of joining the points
    either side with a straight line.
    """
    from qcsane.files import atomic_write

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.8), constrained_layout=True)
    clean = [r for r in rows if r[group] == "clean"]
    if clean:
        ax.axhline(clean[0]["mean_return"], color="black", ls="--", lw=1, label="clean")
    for name in dict.fromkeys(r[group] for r in rows if r[group] != "clean"):
        mine = [r for r in rows if r[group] == name]
        at = (neutral or {}).get(name)
        if clean and at is not None and all(r[x] != at for r in mine):
            mine.append({**clean[0], group: name, x: at})
        mine.sort(key=lambda r: r[x])
        xs, ys = [r[x] for r in mine], np.array([r["mean_return"] for r in mine])
        sd = np.array([r["std_return"] for r in mine])
        ax.errorbar(xs, ys, yerr=sd, marker="o", capsize=3, label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(textwrap.fill(title, 70), fontsize=10)  # wrapped: a long title was cut at the right edge
    ax.legend(fontsize=8)
    out = atomic_write(Path(path), lambda fh: fig.savefig(fh, format="png", dpi=130))
    plt.close(fig)
    return out


def pareto_figure(rows: list[dict], path: str | Path, title: str, goal_ratio: float, goal_kept: float) -> str:
    """Return kept against the energy ratio with weight reads, one point per model (``rows``: ``group``,
    ``ratio_reads``, ``kept``, ``front``), one colour per group; the front joined by a dashed line; the goal's
    two thresholds and the break-even ratio 1 as thin lines. Returns the caption."""
    from qcsane.files import atomic_write

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.4), constrained_layout=True)
    for i, group in enumerate(dict.fromkeys(r["group"] for r in rows)):
        mine = [r for r in rows if r["group"] == group]
        xs, ys = [r["ratio_reads"] for r in mine], [r["kept"] for r in mine]
        ax.scatter(xs, ys, color=f"C{i % 10}", marker="os^Dv<>p*h"[i // 10 % 10], label=f"{group} (n={len(mine)})")
    edge = sorted((r["ratio_reads"], r["kept"]) for r in rows if r["front"])
    ax.plot(*zip(*edge), color="black", ls="--", lw=1, label="Pareto front")
    ax.axvline(1.0, color="grey", lw=0.8)
    ax.axvline(goal_ratio, color="tab:red", lw=0.8, ls=":")
    ax.axhline(goal_kept, color="tab:red", lw=0.8, ls=":")
    ax.set_xlabel("energy ratio MLP / spiking, with one weight read per event and per MAC")
    ax.set_ylabel("return kept (of the variant's unregularised median)")
    ax.set_title(textwrap.fill(title, 70), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    atomic_write(Path(path), lambda fh: fig.savefig(fh, format="png", dpi=130))
    plt.close(fig)
    reached = sum(r["ratio_reads"] >= goal_ratio and r["kept"] >= goal_kept for r in rows)
    return (
        f"{len(rows)} models, {sum(r['front'] for r in rows)} on the front; red dotted: the goal "
        f"({goal_ratio:g}x with reads, {goal_kept:.0%} of the return kept), reached by {reached}; grey: break-even"
    )
