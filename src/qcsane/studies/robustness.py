"""The robustness study (Fig. 5): Gaussian noise in one observation dimension at a time.

Every cell (dimension, sigma) is evaluated over seeds x episodes of deterministic
episodes; all of them, and the clean baseline, run as one batch of environments with one
policy forward per step, split over worker processes (one per core). The grid is
incremental: finished chunks of episodes are appended to ``robustness_partial.jsonl`` as
they finish (fsynced; a line a crash cut short is removed before the next append), so an
interrupted grid (Ctrl-C, a crash, a sweep's retry) reruns only the missing episodes; the
partial file is removed once the grid's files are written.

A grid runs under the output folder's run lock (one writer: a second ``qcsane robustness``
or a sweep's study on the same run is refused), and ``robustness.json``, written last, is
the grid's commit record: its settings and its summary in one file, so a crash between
files never pairs a new summary with old settings (readers take the summary from it).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qcsane.errors import ModelError, StudyError
from qcsane.evaluation import Episode, run_episodes
from qcsane.files import (
    append_lines,
    atomic_write_bytes,
    atomic_write_json,
    file_sha256,
    read_csv,
    repair_lines,
    write_csv,
)
from qcsane.model import Model
from qcsane.rundir.zoo import resolve_model
from qcsane.seeds import SeedStream, derive_seed
from qcsane.studies import defaults
from qcsane.studies.noise import GaussianSensorNoise
from qcsane.studies.noise import SensorNoise as SensorNoise  # its documented home is this module
from qcsane.studies.plots import heatmaps
from qcsane.studies.tables import count, markdown_table, mean_std

CLEAN = -1  # the "dimension" of the clean baseline rows


@dataclass(frozen=True)
class Cell:
    """One episode of the grid: where the noise goes and which seeds."""

    dim: int
    sigma: float
    seed: int
    episode: int


def parse_dims(spec: str, obs_dim: int) -> list[int]:
    """'all' or a comma list like '0,3,5'; refuses dimensions outside the observation."""
    if spec == "all":
        return list(range(obs_dim))
    try:
        dims = [int(x) for x in spec.split(",") if x.strip() != ""]
    except ValueError as exc:
        raise StudyError(f"dims must be 'all' or comma-separated integers, got {spec!r}") from exc
    bad = [d for d in dims if not 0 <= d < obs_dim]
    if bad or not dims:
        raise StudyError(f"unknown observation dimension(s) {bad or spec}: the model has dimensions 0..{obs_dim - 1}")
    return dims


def grid_cells(dims: Sequence[int], sigmas: Sequence[float], seeds: int, episodes: int) -> list[Cell]:
    """The clean baseline (dim = -1, sigma = 0) followed by every (dim, sigma) cell."""
    if any(s < 0 for s in sigmas):
        raise StudyError(f"sigmas must be >= 0, got {list(sigmas)}")
    if seeds < 1 or episodes < 1:
        raise StudyError("seeds and episodes must be at least 1")
    cells = [Cell(CLEAN, 0.0, s, e) for s in range(seeds) for e in range(episodes)]
    cells += [Cell(d, float(sig), s, e) for d in dims for sig in sigmas for s in range(seeds) for e in range(episodes)]
    return cells


def cell_episode(cell: Cell, agent: int, noise_space: str) -> Episode:
    """Reset seed from (seed, episode) alone, so every cell sees the same starts as the baseline."""
    corruption = None if cell.dim == CLEAN else GaussianSensorNoise(cell.dim, cell.sigma)
    noise_seed = derive_seed(
        cell.seed, SeedStream.ROBUSTNESS_NOISE, cell.episode, cell.dim + 1, round(cell.sigma * 1e6)
    )
    reset_seed = derive_seed(cell.seed, SeedStream.ROBUSTNESS_RESET, cell.episode)
    return Episode(agent, reset_seed, corruption, noise_seed, noise_space)


# ---------------------------------------------------------------------------- running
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


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """(agent, dim, sigma) -> mean and std of the episode returns."""
    groups: dict[tuple[int, int, float], list[float]] = defaultdict(list)
    for r in rows:
        groups[(int(r["agent"]), int(r["dim"]), float(r["sigma"]))].append(float(r["return"]))
    return [
        {"agent": a, "dim": d, "sigma": s, "mean": float(np.mean(v)), "std": float(np.std(v)), "n": len(v)}
        for (a, d, s), v in sorted(groups.items())
    ]


def robustness_table(summary: list[dict[str, Any]], sigmas: Sequence[float], agent: int) -> str:
    """The paper's layout: one row per dimension, one '(mean, std)' cell per sigma."""
    cells = {(r["dim"], r["sigma"]): r for r in summary if r["agent"] == agent}
    rows: list[list[Any]] = []
    clean = cells.get((CLEAN, 0.0))
    if clean:
        rows.append(["clean", *(mean_std(clean["mean"], clean["std"]) for _ in sigmas)])
    for d in sorted({k[0] for k in cells if k[0] != CLEAN}):
        rows.append([d, *(mean_std(cells[(d, s)]["mean"], cells[(d, s)]["std"]) for s in sigmas)])
    return markdown_table(["dim", *(f"sigma={s:g}" for s in sigmas)], rows)


def kept(noisy: Any, clean: Any) -> float:
    """The share of the clean return kept under noise: mean of noisy / clean (NaN if a clean return is <= 0).

    The one definition behind "kept" in ``qcsane report`` and ``qcsane compare``; a share is
    undefined where the clean return is not positive.
    """
    noisy, clean = np.asarray(noisy, dtype=float), np.asarray(clean, dtype=float)
    if (clean <= 0).any():
        return float("nan")
    return float(np.mean(noisy / clean))


def heatmap_matrix(summary: list[dict[str, Any]], sigmas: Sequence[float], agent: int) -> tuple[list[int], np.ndarray]:
    """Dimensions and a [dims, sigmas] matrix of mean returns for one agent."""
    cells = {(r["dim"], r["sigma"]): r["mean"] for r in summary if r["agent"] == agent}
    dims = sorted({k[0] for k in cells if k[0] != CLEAN})
    return dims, np.array([[cells[(d, float(s))] for s in sigmas] for d in dims])


# ---------------------------------------------------------------------------- the study
def grid_params(**settings: Any) -> dict[str, Any]:
    """The settings of one robustness grid (what a cached grid is recognised by): the defaults, updated."""
    unknown = sorted(set(settings) - set(defaults.ROBUSTNESS))
    if unknown:
        raise StudyError(f"unknown robustness setting(s) {', '.join(unknown)}; known: {', '.join(defaults.ROBUSTNESS)}")
    out = {**defaults.ROBUSTNESS, **{k: v for k, v in settings.items() if v is not None}}
    out["sigmas"] = [float(s) for s in out["sigmas"]]
    return out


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
    sigmas = params["sigmas"]
    clean = {r["agent"]: r["mean"] for r in summary if r["dim"] == CLEAN}
    panels = [
        (
            f"{model.env_id} agent {m}" + (" (selected)" if m == model.selected else "") + f", clean {clean[m]:.0f}",
            *heatmap_matrix(summary, sigmas, m),
        )
        for m in members
    ]
    title = f"{model.env_id}: return with Gaussian noise on one state dimension"
    title += f" ({count(params['seeds'], 'seed')} x {count(params['episodes'], 'episode')} per cell)"
    heatmaps(panels, sigmas, out / "robustness_heatmap.png", noise_space=params["noise_space"], title=title)
    table = "".join(
        f"### agent {m}\n\n" * (len(members) > 1) + robustness_table(summary, sigmas, m) + "\n" for m in members
    )
    atomic_write_bytes(out / "robustness_table.md", table.encode())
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


def read_meta(folder: str | Path) -> dict[str, Any] | None:
    """A folder's committed grid (``robustness.json``: settings, model, summary), or None."""
    try:
        return dict(json.loads((Path(folder) / "robustness.json").read_text()))
    except (OSError, ValueError):
        return None


def read_summary(folder: str | Path) -> list[dict[str, Any]]:
    """The committed summary of a folder's grid, typed as :func:`summarize` returns it.

    From ``robustness.json``, which holds it with its settings; grids written by older
    versions have it in ``robustness_summary.csv`` alone.
    """
    meta = read_meta(folder)
    if meta is not None and "summary" in meta:
        rows = meta["summary"]
    else:
        rows = read_csv(Path(folder) / "robustness_summary.csv")
    return [{k: (float(v) if k in ("sigma", "mean", "std") else int(v)) for k, v in r.items()} for r in rows]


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
