"""What a run writes while it trains: metrics.csv, TensorBoard events, a progress display."""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from qcsane.files import write_csv
from qcsane.rundir.layout import METRICS


class RunLogger:
    """Writes the epoch rows to metrics.csv and TensorBoard and shows progress.

    On a terminal the progress is a live bar; written to a file or pipe it is a plain
    line every twentieth of the run (a bar's redraws would fill a log with control codes).
    """

    def __init__(
        self,
        run_dir: Path | None,
        progress: bool = False,
        tensorboard: bool = True,
        guard: Callable[[], None] | None = None,
    ) -> None:
        self.run_dir, self.progress_enabled, self.tensorboard = run_dir, progress, tensorboard
        # called before every write to the run directory: raises when this process may not write
        # (it lost the directory's lease); events not yet written are then dropped, never flushed
        self.guard = guard or (lambda: None)
        self._refused = False
        self.rows: list[dict[str, Any]] = []
        self._writer: Any = None
        self._progress: Any = None
        self._task: Any = None
        self._purge_step: int | None = None
        self._plain: dict[str, Any] | None = None  # progress as plain lines: total, every, start time/step

    def _check(self) -> None:
        try:
            self.guard()
        except BaseException:
            self._refused = True
            raise

    def _tb(self):
        if self._writer is None and self.tensorboard and self.run_dir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._check()
            # events are written only by flush(), after the guard: never by the writer's own timer
            self._writer = SummaryWriter(
                log_dir=str(self.run_dir / "tensorboard"),
                purge_step=self._purge_step,
                max_queue=1_000_000,
                flush_secs=10**9,
            )
        return self._writer

    def resume(self, rows: list[dict[str, Any]], step: int) -> None:
        """Continue after a checkpoint: its rows are metrics.csv now; TensorBoard events after its step are dropped.

        Rows written after the checkpoint by the run that crashed are discarded with it: the
        resumed run writes them again.
        """
        self.rows = list(rows)
        self._purge_step = step + 1
        if self.run_dir is not None:
            if self.rows:  # fenced: the guard is asked right before the file replaces the old one
                write_csv(self.run_dir / METRICS, self.rows, self._check)
            else:
                self._check()
                (self.run_dir / METRICS).unlink(missing_ok=True)

    def sync(self) -> None:
        """Flush the TensorBoard events and make them durable (fsync)."""
        if self._writer is None or self.run_dir is None:
            return
        self._check()
        self._writer.flush()
        for events in (self.run_dir / "tensorboard").glob("events.out.tfevents.*"):
            fd = os.open(events, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

    def start(self, total: int, step: int, warmup: int = 0) -> None:
        """``warmup``: the steps of random actions (no policy, usually no updates), far faster than the rest."""
        if not self.progress_enabled:
            return
        if not sys.stdout.isatty():
            self._plain = {"total": total, "every": max(total // 20, 1), "t0": time.perf_counter(), "s0": step}
            self._plain["warmup"] = warmup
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
        elif self._plain is not None and step % self._plain["every"] == 0:
            p, now = self._plain, time.perf_counter()
            # the rate of the last interval: random start steps are far faster than steps with updates,
            # so an interval of the warm-up says nothing of the time left
            # (a compile inside the interval is not a rate either: its seconds are left out)
            rate = (step - p["s0"]) / max(now - p["t0"] - p.pop("excluded", 0.0), 1e-9)
            warm = step <= p["warmup"]  # an interval ending where the warm-up ends was all warm-up: no rate of the rest
            p["t0"], p["s0"] = now, step
            left = (p["total"] - step) / max(rate, 1e-9)
            if step >= p["total"]:
                when = "done"
            elif warm:
                when = "random warm-up: the time left is known after it"
            else:
                when = f"about {left / 60:.1f} min left"
            print(
                f"train: step {step}/{p['total']} ({100 * step / p['total']:.0f}%), {rate:.1f} steps/s, {when}",
                flush=True,
            )

    def notice(self, message: str) -> None:
        """A message for the person watching the progress (e.g. that the update compiles: busy, not stalled)."""
        if not self.progress_enabled:
            return
        self.message(message)

    def announce_compile(self, model: Any) -> bool:
        """Before the first update of a compiled update in this process: say it compiles (minutes on a CPU
        with an empty cache: a silent first epoch looks like a stall). True when it is that update."""
        if model.update_compiled or model.runtime.backend != "compiled-update":
            return False
        from qcsane.caches import compile_cache_dir

        model.update_compiled = True
        cache = compile_cache_dir()
        warm = cache.is_dir() and any(cache.iterdir())
        how = (
            "its compile cache is warm: usually under a minute"
            if warm
            else "first time on this machine: one to several minutes on a CPU; later runs reuse its cache"
        )
        self.notice(f"compiling the update (torch.compile of the whole update; {how}) ...")
        return True

    def compiled(self, seconds: float) -> None:
        """The compile took ``seconds``: leave them out of the rate (and so of the time left), say so."""
        if not self.progress_enabled:
            return
        if self._plain is not None:
            self._plain["excluded"] = self._plain.get("excluded", 0.0) + seconds
        self.message(f"compiled the update in {seconds:.0f} s (left out of the time-left estimate)")

    def scalar(self, tag: str, value: float, step: int) -> None:
        writer = self._tb()
        if writer is not None:
            writer.add_scalar(tag, value, step)

    def epoch(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        if self.run_dir is not None:  # fenced: the guard is asked right before the file replaces the old one
            write_csv(self.run_dir / METRICS, self.rows, self._check)
        writer = self._tb()
        if writer is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)) and math.isfinite(v):
                    writer.add_scalar(f"epoch/{k}", v, row["step"])
            self._check()
            writer.flush()
        returns = " ".join(f"{row[k]:.1f}" for k in row if k.startswith("eval_return_agent"))
        heldout = f", held-out {row['eval_return_heldout']:.1f}" if "eval_return_heldout" in row else ""
        info = f"test returns per agent [{returns}] (selection episodes), selected {row['selected_agent']}{heldout}"
        if self._progress is not None:
            self._progress.update(self._task, completed=row["step"], fps=f"{row['fps']:.0f}", info=info)
            self._progress.console.print(f"epoch {row['epoch']} step {row['step']}: {info}")
        elif self._plain is not None:
            print(f"epoch {row['epoch']} step {row['step']}: {info}", flush=True)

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
            if not self._refused:
                try:
                    self._check()
                except Exception:  # not ours to write any more: its queued events are dropped
                    pass
            if not self._refused:
                self._writer.close()
            self._writer = None
