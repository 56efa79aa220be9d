"""Figures: Fig. 5-style robustness heatmaps (annotated, one colour scale across panels)."""

from __future__ import annotations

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
) -> Path:
    """One annotated heatmap per (title, dims, [dims, sigmas] matrix), side by side, shared scale."""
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
    for ax, (title, dims, matrix) in zip(axes[0], panels):
        image = ax.imshow(matrix, cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto")
        ax.set_xticks(range(len(sigmas)), [f"{s:g}" for s in sigmas])
        ax.set_yticks(range(len(dims)), [str(d) for d in dims])
        ax.set_xlabel("noise std sigma")
        ax.set_ylabel("state dimension")
        ax.set_title(title, fontsize=10)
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

    def write(fh):
        fig.savefig(fh, format="png", dpi=130)

    out = atomic_write(Path(path), write)
    plt.close(fig)
    return out
