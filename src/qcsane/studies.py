"""``qcsane robustness | sensitivity | compare``: the paper's Fig. 5, Table II and Table III."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from qcsane import robustness as rb
from qcsane.logger import read_csv, write_csv
from qcsane.plots import heatmaps
from qcsane.runio import atomic_write_bytes, atomic_write_json

# Fields a sensitivity study may vary; anything else differing between runs is refused.
IGNORED_FIELDS = {"device", "fast"}


def resolve_model(target: str, which: str = "best") -> tuple[Path, Path]:
    """(model file, folder the outputs go to) for a run directory or a model file."""
    path = Path(target)
    if path.is_dir():
        model = path / f"model_{which}.pt"
        if not model.exists():
            raise ValueError(f"run {path} has no model_{which}.pt (has it finished an epoch?)")
        return model, path
    if not path.exists():
        raise ValueError(f"no run directory or model at {path}")
    return path, path.parent


def grid_params(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "sigmas": [float(s) for s in args.sigmas],
        "seeds": args.seeds,
        "episodes": args.episodes,
        "dims": args.dims,
        "noise_space": args.noise_space,
        "agent": args.agent,
        "model": args.model,
    }


def run_robustness(
    target: str, params: dict[str, Any], out: Path | None = None, workers: int | None = None, show_progress: bool = True
) -> dict[str, Any]:
    """Run (and write) one robustness grid; returns its summary and metadata."""
    from qcsane.agent import QCSANE

    model_path, folder = resolve_model(target, params["model"])
    out = Path(out) if out is not None else folder
    agent = QCSANE.load(model_path, device="cpu")
    dims = rb.parse_dims(params["dims"], agent.spec.obs_dim)
    cells = rb.grid_cells(dims, params["sigmas"], params["seeds"], params["episodes"])
    members = list(range(agent.config.n_agents)) if params["agent"] == "all" else [agent.selected]
    episodes = [rb.cell_episode(c, m, params["noise_space"]) for m in members for c in cells]
    start = time.perf_counter()
    returns, lengths = _with_progress(model_path, episodes, workers, show_progress)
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
    summary = rb.summarize(rows)
    write_csv(out / "robustness.csv", rows)
    write_csv(out / "robustness_summary.csv", summary)
    sigmas = params["sigmas"]
    clean = {r["agent"]: r["mean"] for r in summary if r["dim"] == rb.CLEAN}
    panels = [
        (
            f"{agent.env_id} agent {m}" + (" (selected)" if m == agent.selected else "") + f", clean {clean[m]:.0f}",
            *rb.heatmap_matrix(summary, sigmas, m),
        )
        for m in members
    ]
    heatmaps(panels, sigmas, out / "robustness_heatmap.png")
    table = "".join(
        f"### agent {m}\n\n" * (len(members) > 1) + rb.markdown_table(summary, sigmas, m) + "\n" for m in members
    )
    atomic_write_bytes(out / "robustness_table.md", table.encode())
    meta = {
        "params": params,
        "model": str(model_path),
        "env_id": agent.env_id,
        "episodes": len(episodes),
        "steps": int(lengths.sum()),
        "seconds": round(seconds, 2),
        "selected": agent.selected,
    }
    atomic_write_json(out / "robustness.json", meta)
    return {"summary": summary, "meta": meta, "out": out}


def _with_progress(model_path, episodes, workers, show_progress):
    if not show_progress:
        return rb.run_grid(model_path, episodes, workers)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

    with Progress(
        "[bold]robustness", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn()
    ) as bar:
        task = bar.add_task("episodes", total=len(episodes))
        return rb.run_grid(model_path, episodes, workers, progress=lambda k: bar.advance(task, k))


def cached_or_run(run: str, params: dict[str, Any], workers: int | None) -> list[dict[str, Any]]:
    """The run's robustness summary, reused when it was made with the same grid."""
    folder = Path(run)
    meta_file = folder / "robustness.json"
    if meta_file.exists() and json.loads(meta_file.read_text()).get("params") == params:
        return [
            {k: (float(v) if k in ("sigma", "mean", "std") else int(v)) for k, v in r.items()}
            for r in read_csv(folder / "robustness_summary.csv")
        ]
    return run_robustness(run, params, workers=workers)["summary"]


def run_configs(runs: list[str]) -> list[dict[str, Any]]:
    infos = []
    for run in runs:
        f = Path(run) / "config.json"
        if not f.exists():
            raise ValueError(f"{run} is not a run directory (no config.json)")
        infos.append(json.loads(f.read_text()))
    envs = {i["env"]["env_id"] for i in infos}
    if len(envs) > 1:
        raise ValueError(f"runs are on different environments: {', '.join(sorted(envs))}")
    return infos


def varied_field(infos: list[dict[str, Any]], named: str | None) -> str:
    """The one Config field the runs differ in; refuses any other difference by name."""
    keys = set().union(*(i["config"] for i in infos)) - IGNORED_FIELDS
    differing = sorted(k for k in keys if len({json.dumps(i["config"].get(k)) for i in infos}) > 1)
    allowed = [named] if named else ["quantiles", "n_agents"]
    extra = [k for k in differing if k not in allowed]
    if extra:
        raise ValueError(
            f"runs differ in {', '.join(extra)} besides {' or '.join(allowed)}; "
            "a sensitivity study varies one parameter"
        )
    if len(differing) != 1:
        raise ValueError(
            f"runs must differ in exactly one of {', '.join(allowed)}; they differ in "
            f"{', '.join(differing) or 'nothing'}"
        )
    return differing[0]


def cmd_robustness(args: argparse.Namespace) -> int:
    result = run_robustness(
        args.target, grid_params(args), Path(args.out) if args.out else None, args.workers, not args.no_progress
    )
    meta = result["meta"]
    print(
        f"{meta['episodes']} episodes, {meta['steps']} steps in {meta['seconds']:.1f} s; "
        f"wrote robustness.csv, robustness_summary.csv, robustness_heatmap.png, robustness_table.md to "
        f"{result['out']}"
    )
    return 0


def cmd_sensitivity(args: argparse.Namespace) -> int:
    if len(args.runs) < 2:
        raise ValueError("sensitivity needs at least two runs")
    infos = run_configs(args.runs)
    field = varied_field(infos, args.parameter)
    params = grid_params(args)
    summaries = [cached_or_run(r, params, args.workers) for r in args.runs]
    sigmas = params["sigmas"]
    labels = [str(i["config"][field]) for i in infos]
    rows, means, stds = [], {}, {}
    for d in sorted({r["dim"] for r in summaries[0] if r["dim"] != rb.CLEAN}):
        for s in sigmas:
            vals = [next(r["mean"] for r in summ if r["dim"] == d and r["sigma"] == s) for summ in summaries]
            means[(d, s)], stds[(d, s)] = float(np.mean(vals)), float(np.std(vals))
            rows.append(
                {
                    "dim": d,
                    "sigma": s,
                    "mean": means[(d, s)],
                    "std": stds[(d, s)],
                    **{f"{field}={lab}": v for lab, v in zip(labels, vals)},
                }
            )
    out = Path(args.out)
    write_csv(out / "sensitivity.csv", rows)
    dims = sorted({d for d, _ in means})
    header = "| dim | " + " | ".join(f"sigma={s:g}" for s in sigmas) + " |\n" + "|---" * (len(sigmas) + 1) + "|\n"
    body = "".join(
        f"| {d} | " + " | ".join(f"({means[(d, s)]:.1f}, {stds[(d, s)]:.1f})" for s in sigmas) + " |\n" for d in dims
    )
    md = f"Sensitivity to {field} over {', '.join(labels)}: (mean, std) across runs\n\n" + header + body
    atomic_write_bytes(out / "sensitivity.md", md.encode())
    tex = [
        "\\begin{tabular}{l" + "c" * len(sigmas) + "}",
        "\\hline",
        "dim & " + " & ".join(f"$\\sigma={s:g}$" for s in sigmas) + " \\\\",
        "\\hline",
    ]
    tex += [
        f"{d} & " + " & ".join(f"({means[(d, s)]:.1f}, {stds[(d, s)]:.1f})" for s in sigmas) + " \\\\" for d in dims
    ]
    tex += ["\\hline", "\\end{tabular}"]
    atomic_write_bytes(out / "sensitivity.tex", ("\n".join(tex) + "\n").encode())
    std_matrix = np.array([[stds[(d, s)] for s in sigmas] for d in dims])
    heatmaps(
        [(f"std across {field}", dims, std_matrix)],
        sigmas,
        out / "sensitivity_std_heatmap.png",
        colorbar_label="std of mean return",
        cmap="magma",
    )
    print(
        f"sensitivity to {field} ({', '.join(labels)}): wrote sensitivity.md/.tex/.csv and "
        f"sensitivity_std_heatmap.png to {out}"
    )
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    run_configs(args.runs)  # same environment, real run directories
    params = grid_params(args)
    summaries = [cached_or_run(r, params, args.workers) for r in args.runs]
    names = args.labels or [Path(r).name for r in args.runs]
    if len(names) != len(args.runs):
        raise ValueError("--labels needs one label per run")
    sigmas = params["sigmas"]
    panels = []
    for name, summ in zip(names, summaries):
        sel = next(r["agent"] for r in summ)
        panels.append((name, *rb.heatmap_matrix(summ, sigmas, sel)))
    out = Path(args.out)
    heatmaps(panels, sigmas, out / "compare_heatmap.png")
    dims = panels[0][1]
    lines = ["| dim | " + " | ".join(names) + " | keeps most |", "|---" * (len(names) + 2) + "|"]
    for i, d in enumerate(dims):
        vals = [float(p[2][i].mean()) for p in panels]
        lines.append(f"| {d} | " + " | ".join(f"{v:.1f}" for v in vals) + f" | {names[int(np.argmax(vals))]} |")
    text = "Mean return over sigmas " + ", ".join(f"{s:g}" for s in sigmas) + " per dimension\n\n" + "\n".join(lines)
    atomic_write_bytes(out / "compare_table.md", (text + "\n").encode())
    print(f"wrote compare_heatmap.png and compare_table.md to {out}")
    return 0


def add_grid_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sigmas", type=float, nargs="+", default=list(rb.DEFAULT_SIGMAS))
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--episodes", type=int, default=5, help="episodes per seed and cell")
    p.add_argument("--dims", default="all", help="'all' or a comma list such as 0,3,5")
    p.add_argument("--noise-space", choices=["raw", "normalized"], default="raw")
    p.add_argument("--agent", choices=["selected", "all"], default="selected")
    p.add_argument("--model", choices=["best", "last"], default="best", help="which model of a run directory")
    p.add_argument("--workers", type=int, help="processes (default: one per core)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robustness", help="Fig. 5: noise in one state dimension at a time")
    p.add_argument("target", help="run directory or model file")
    p.add_argument("--out", help="output folder (default: the run directory)")
    p.add_argument("--no-progress", action="store_true")
    add_grid_flags(p)
    p.set_defaults(func=cmd_robustness)
    p = sub.add_parser("sensitivity", help="Tables II/III: runs differing in quantiles or n_agents")
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", required=True)
    p.add_argument("--parameter", choices=["quantiles", "n_agents"], help="the varied field (default: detected)")
    add_grid_flags(p)
    p.set_defaults(func=cmd_sensitivity)
    p = sub.add_parser("compare", help="Fig. 5 panels of several variants on one colour scale")
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", required=True)
    p.add_argument("--labels", nargs="+", help="panel titles (default: run folder names)")
    add_grid_flags(p)
    p.set_defaults(func=cmd_compare)
