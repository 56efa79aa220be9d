"""Running a robustness grid (:mod:`qcsane.studies.paper.robustness`): a pool of worker processes, the
incremental cache of finished episodes, the run lock and the commit record; its execution.

The episodes run as one batch of environments per chunk, chunks over worker processes (one per core).
Finished chunks are appended to ``robustness_partial.jsonl`` as they finish (fsynced; a line a crash cut
short is removed before the next append), so an interrupted grid reruns only the missing episodes; the
partial file is removed once the grid's files are written, ``robustness.json`` last (the commit record).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from qcsane.errors import ModelError
from qcsane.evaluation import Episode, run_episodes
from qcsane.files import append_lines, atomic_write_bytes, atomic_write_json, file_sha256, repair_lines, write_csv
from qcsane.model import Model
from qcsane.rundir.zoo import resolve_model
from qcsane.studies.paper.robustness import cell_episode, grid_cells, parse_dims, read_meta, read_summary, summarize
from qcsane.studies.paper.robustness_figures import write_figures

_WORKER: dict[str, Any] = {}


def _worker_init(model_path: str, device: str) -> None:
    import torch

    torch.set_num_threads(1)
    _WORKER["model"] = Model.load(model_path, device=device)


def _worker_run(job: tuple[str, list[Episode], int]) -> tuple[np.ndarray, np.ndarray]:
    env_id, episodes, max_ep_len = job
    return run_episodes(_WORKER["model"], env_id, episodes, max_ep_len)


def run_grid(
    model_path: str | Path,
    episodes: list[Episode],
    workers: int | None = None,
    chunks_per_worker: int = 4,
    progress: Callable[[int], None] | None = None,
    device: str = "cpu",
    on_chunk: Callable[[int, int, np.ndarray, np.ndarray], None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Returns and lengths of ``episodes`` for the model at ``model_path``, over worker processes.

    The episodes run in chunks (batched within each); ``on_chunk(a, b, returns, lengths)``
    sees each finished chunk ``episodes[a:b]`` as soon as it is done, so a caller can keep
    finished work when the grid is interrupted.
    """
    model = Model.load(model_path, device=device)
    env_id, max_ep_len = model.env_id, model.config.max_ep_len
    workers = max(1, min(workers or os.cpu_count() or 1, len(episodes)))
    n_chunks = min(len(episodes), max(workers * chunks_per_worker, -(-len(episodes) // CHUNK_EPISODES)))
    bounds = np.linspace(0, len(episodes), n_chunks + 1).astype(int)
    spans = list(zip(bounds[:-1].tolist(), bounds[1:].tolist()))
    jobs = [(env_id, episodes[a:b], max_ep_len) for a, b in spans]
    returns, lengths = np.zeros(len(episodes)), np.zeros(len(episodes), dtype=np.int64)
    if workers == 1:
        results: Any = (run_episodes(model, env_id, eps, max_ep_len) for _, eps, _ in jobs)
        _collect(spans, results, returns, lengths, progress, on_chunk)
        return returns, lengths
    ctx = mp.get_context("spawn")  # no torch state shared with a forked parent
    with ctx.Pool(workers, initializer=_worker_init, initargs=(str(model_path), device)) as pool:
        _collect(spans, pool.imap(_worker_run, jobs), returns, lengths, progress, on_chunk)
    return returns, lengths


CHUNK_EPISODES = 100
"""At most this many episodes per chunk: the unit of work kept when a grid is interrupted."""


def _collect(spans, results, returns, lengths, progress, on_chunk) -> None:
    for (a, b), (r, ln) in zip(spans, results):
        returns[a:b], lengths[a:b] = r, ln
        if on_chunk:
            on_chunk(a, b, r, ln)
        if progress:
            progress(b - a)


def run_robustness(
    target: str | Path,
    params: dict[str, Any],
    out: Path | None = None,
    workers: int | None = None,
    show_progress: bool = True,
    check: Callable[[Model, Path], None] | None = None,
) -> dict[str, Any]:
    """Run (and write) one robustness grid; returns its summary and metadata. ``check(model, path)`` (the
    command line's refusal of an untrained model) sees the model before anything is written."""
    from qcsane.rundir import RunLock

    model_path, folder = resolve_model(target, params["model"])
    model = Model.load(model_path, device="cpu")
    if check is not None:
        check(model, model_path)
    out = Path(out) if out is not None else folder
    with RunLock(out):
        return _run_locked(model, model_path, out, params, workers, show_progress)


def _run_locked(
    model: Model, model_path: Path, out: Path, params: dict[str, Any], workers: int | None, show_progress: bool
) -> dict[str, Any]:
    dims = parse_dims(params["dims"], model.spec.obs_dim)
    cells = grid_cells(dims, params["sigmas"], params["seeds"], params["episodes"])
    members = list(range(model.config.n_agents)) if params["agent"] == "all" else [model.selected]
    episodes = [cell_episode(c, m, params["noise_space"]) for m in members for c in cells]
    start = time.perf_counter()
    returns, lengths = _incremental(out / PARTIAL, model_path, params, episodes, workers, show_progress)
    seconds = time.perf_counter() - start
    rows = [
        {
            "agent": m,
            "dim": c.dim,
            "sigma": c.sigma,
            "seed": c.seed,
            "episode": c.episode,
            "return": float(r),
            "length": int(ln),
        }
        for (m, c), r, ln in zip([(m, c) for m in members for c in cells], returns, lengths)
    ]
    summary = summarize(rows)
    write_csv(out / "robustness.csv", rows)
    write_csv(out / "robustness_summary.csv", summary)
    write_figures(out, model.env_id, model.selected, members, summary, params)
    meta = {
        "params": params,
        "model": str(model_path),
        "model_sha256": file_sha256(model_path),
        "env_id": model.env_id,
        "episodes": len(episodes),
        "steps": int(lengths.sum()),
        "seconds": round(seconds, 2),
        "selected": model.selected,
    }
    atomic_write_json(out / "robustness.json", {**meta, "summary": summary})  # the commit record, last
    (out / PARTIAL).unlink(missing_ok=True)
    return {"summary": summary, "meta": meta, "out": out}


PARTIAL = "robustness_partial.jsonl"
"""Finished episodes of an unfinished grid: a header line (settings, model hash), then one line per episode."""


def _incremental(
    partial: Path,
    model_path: Path,
    params: dict[str, Any],
    episodes: list[Episode],
    workers: int | None,
    show_progress: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Run the episodes that ``partial`` does not hold yet, appending each finished chunk to it."""
    header = {"params": params, "model_sha256": file_sha256(model_path)}
    done: dict[int, tuple[float, int]] = {}
    if partial.exists():
        lines = partial.read_text().splitlines()
        if lines and _json_or_none(lines[0]) == header:
            for line in lines[1:]:
                row = _json_or_none(line)  # a line cut short by a crash is simply run again
                if isinstance(row, dict) and {"i", "return", "length"} <= set(row):
                    done[int(row["i"])] = (float(row["return"]), int(row["length"]))
    todo = [i for i in range(len(episodes)) if i not in done]
    partial.parent.mkdir(parents=True, exist_ok=True)
    if done:
        repair_lines(partial)  # a line cut short by a crash must not swallow the next record
    else:
        atomic_write_bytes(partial, (json.dumps(header) + "\n").encode())

    def keep(a: int, b: int, r: np.ndarray, ln: np.ndarray) -> None:
        rows = [{"i": i, "return": float(ret), "length": int(length)} for i, ret, length in zip(todo[a:b], r, ln)]
        append_lines(partial, [json.dumps(row) for row in rows])

    if todo:
        r, ln = _with_progress(model_path, [episodes[i] for i in todo], workers, show_progress, keep)
        done.update({i: (float(a), int(b)) for i, a, b in zip(todo, r, ln)})
    returns = np.array([done[i][0] for i in range(len(episodes))])
    lengths = np.array([done[i][1] for i in range(len(episodes))], dtype=np.int64)
    return returns, lengths


def _json_or_none(line: str) -> Any:
    try:
        return json.loads(line)
    except ValueError:
        return None


def _with_progress(model_path: Path, episodes: list[Episode], workers: int | None, show_progress: bool, on_chunk):
    if not show_progress:
        return run_grid(model_path, episodes, workers, on_chunk=on_chunk)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

    with Progress(
        "[bold]robustness", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn()
    ) as bar:
        task = bar.add_task("episodes", total=len(episodes))
        return run_grid(model_path, episodes, workers, progress=lambda k: bar.advance(task, k), on_chunk=on_chunk)


def cached_or_run(run: str | Path, params: dict[str, Any], workers: int | None, out: Path) -> list[dict[str, Any]]:
    """The run's robustness summary: its own grid when it was made with these settings on this very model
    (its SHA-256), else a grid computed into ``out`` (reused from there on a rerun). A study that compares
    runs never writes into them: a run's own (perhaps expensive) grid is never replaced."""
    try:
        digest: str | None = file_sha256(resolve_model(run, params["model"])[0])
    except ModelError:  # a study's small files keep the grid, not the model: the run's own grid is all there is
        digest = None
    for folder in (Path(run), out):
        meta = read_meta(folder)
        same_model = meta is not None and (digest is None or meta.get("model_sha256") == digest)
        if meta is not None and meta.get("params") == params and same_model:
            return read_summary(folder)
    return run_robustness(run, params, out, workers=workers, show_progress=False)["summary"]
