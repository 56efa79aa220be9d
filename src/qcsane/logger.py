"""What a run writes while it trains: metrics.csv, TensorBoard events, a progress display."""

from __future__ import annotations

import csv
import io
import math
import subprocess
from pathlib import Path
from typing import Any

from qcsane.runio import atomic_write_bytes


def git_commit() -> str | None:
    """The commit of the source tree qcsane runs from, if it is a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """All rows, columns in order of first appearance, written atomically."""
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, restval="")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_bytes(path, text.getvalue().encode())


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


class RunLogger:
    """Writes the epoch rows to metrics.csv and TensorBoard and drives an optional rich progress bar."""

    def __init__(self, run_dir: Path | None, progress: bool = False, tensorboard: bool = True) -> None:
        self.run_dir, self.progress_enabled, self.tensorboard = run_dir, progress, tensorboard
        self.rows: list[dict[str, Any]] = []
        self._writer: Any = None
        self._progress: Any = None
        self._task: Any = None
        self._purge_step: int | None = None

    def _tb(self):
        if self._writer is None and self.tensorboard and self.run_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(log_dir=str(self.run_dir / "tensorboard"), purge_step=self._purge_step)
        return self._writer

    def resume(self, rows: list[dict[str, Any]], step: int) -> None:
        """Continue after a checkpoint: keep its rows, drop TensorBoard events written after it."""
        self.rows = list(rows)
        self._purge_step = step

    def start(self, total: int, step: int) -> None:
        if not self.progress_enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self._progress = Progress(
            TextColumn("[bold]train"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[fps]} steps/s"),
            TimeRemainingColumn(),
            TextColumn("{task.fields[info]}"),
        )
        self._progress.start()
        self._task = self._progress.add_task("train", total=total, completed=step, fps="-", info="")

    def advance(self, step: int) -> None:
        if self._progress is not None and step % 100 == 0:
            self._progress.update(self._task, completed=step)

    def scalar(self, tag: str, value: float, step: int) -> None:
        writer = self._tb()
        if writer is not None:
            writer.add_scalar(tag, value, step)

    def epoch(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        if self.run_dir is not None:
            write_csv(self.run_dir / "metrics.csv", self.rows)
        writer = self._tb()
        if writer is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)) and math.isfinite(v):
                    writer.add_scalar(f"epoch/{k}", v, row["step"])
            writer.flush()
        returns = " ".join(f"{row[k]:.1f}" for k in row if k.startswith("eval_return_agent"))
        info = f"returns [{returns}] selected {row['selected_agent']}"
        if self._progress is not None:
            self._progress.update(self._task, completed=row["step"], fps=f"{row['fps']:.0f}", info=info)
            self._progress.console.print(f"epoch {row['epoch']} step {row['step']}: {info}")

    def message(self, text: str) -> None:
        if self._progress is not None:
            self._progress.console.print(text)
        else:
            print(text)

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None
