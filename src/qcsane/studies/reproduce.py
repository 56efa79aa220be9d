"""``qcsane reproduce RUN``: does the current code still train this run? Retrain its first epochs, compare.

A run records the commit it trained on; a result table that mixes commits is only as good as the
claim that those commits train alike. This checks the claim instead of assuming it: the run's
recorded config, environment and runtime (backend, precision, threads) train afresh, in a
temporary directory, for its first ``epochs``; every deterministic column of ``metrics.csv``
(all but the wall-clock ones) is compared with the recorded rows. Bit for bit means the current
code on this machine trains the run as it was trained; otherwise the first differing value and
the largest relative difference per column say how far apart they are: parts in a million are
rounding of a logged mean; parts in a thousand and more mean some action changed, by a change of
the code or by a last-bit difference (another CPU's kernels) that carried a membrane potential
across its threshold, which a check on one machine cannot tell apart. The verdict is written to ``RUN/reproduce.json``
(with the commit and CPU that checked it) and ``qcsane report`` lists it beside the runs' commits.
"""

from __future__ import annotations

import json
import math
import platform
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qcsane import rundir
from qcsane.errors import ConfigError, StudyError
from qcsane.files import atomic_write_json, git_commit, read_csv
from qcsane.studies.aggregate import parse_number

if TYPE_CHECKING:
    from qcsane.config import Config

RESULT = "reproduce.json"
"""The verdict, in the run directory."""
WALL_CLOCK = {"time_s", "fps"}
"""Columns that measure the machine, not the training: never compared."""
ROUNDING = 1e-6
"""Differences no larger than this (relative; a float32 ulp is 6e-8) are rounding of a logged mean, not another
training. Anything that changes one action moves an epoch's returns and losses by 1e-3 and more: a change of
the code, or a last-bit difference that carries a spiking neuron across its threshold."""


VECTOR_UNITS = ("avx2", "avx512f", "avx512_bf16", "amx_tile")
"""The CPU features that change which kernels torch runs, and so the rounding of a float sum."""


def cpu_model() -> str:
    """The CPU's model name and its vector units (Linux: /proc/cpuinfo), else what the platform says."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or platform.machine()
    name = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), platform.machine())
    flags = next((ln.split(":", 1)[1].split() for ln in lines if ln.startswith("flags")), [])
    units = [u for u in VECTOR_UNITS if u in flags]
    return f"{name} ({', '.join(units) or 'no AVX2'})"


def compare_rows(recorded: list[dict[str, str]], now: list[dict[str, Any]]) -> dict[str, Any]:
    """Every column both have but the wall clock, row by row: equal, the first difference, the largest
    relative difference per column (|now - recorded| / max(|recorded|, 1e-12); NaN equal to NaN)."""
    columns = [c for c in recorded[0] if c in now[0] and c not in WALL_CLOCK]
    first: dict[str, Any] | None = None
    largest: dict[str, float] = {}
    for old, new in zip(recorded, now):
        for c in columns:
            a, b = parse_number(old[c]), parse_number(str(new[c]))
            if isinstance(a, float) and isinstance(b, float):
                same = a == b or (math.isnan(a) and math.isnan(b))
                relative = 0.0 if same else abs(b - a) / max(abs(a), 1e-12)
            else:
                same, relative = a == b, 0.0 if a == b else math.inf
            largest[c] = max(largest.get(c, 0.0), relative)
            if not same and first is None:
                first = {"step": old.get("step"), "column": c, "recorded": old[c], "now": new[c]}
    differ = {c: v for c, v in largest.items() if v > 0}
    return {
        "rows": min(len(recorded), len(now)),
        "columns": columns,
        "not_compared": sorted(set(recorded[0]) ^ set(now[0])),
        "bit_for_bit": first is None,
        "first_difference": first,
        "largest_relative_difference": dict(sorted(differ.items(), key=lambda kv: -kv[1])),
    }


def reproduce(
    run: str | Path, epochs: int = 1, keep: str | Path | None = None, snapshots: bool = False
) -> dict[str, Any]:
    """Retrain ``run``'s first ``epochs`` with the current code and compare (module docstring); the result
    is also written to ``RUN/reproduce.json``.

    ``keep``: train into this new directory instead of a temporary one and keep it (with every epoch's
    model when ``snapshots``), so a run whose small files alone were kept gets its models back, and the
    verdict says whether they are the run's own. A ``keep`` that holds an earlier retrain of this run (cut short
    by Ctrl-C, a crash or the end of a session, or of fewer epochs) is continued from its checkpoint, exactly."""
    from qcsane.algorithm import QCSANE
    from qcsane.config import Config
    from qcsane.runtime import Runtime

    run = Path(run)
    info_file, metrics = run / rundir.CONFIG, run / rundir.METRICS
    if not info_file.exists() or not metrics.exists():
        raise StudyError(f"{run} is not a run directory (config.json and metrics.csv)")
    if epochs < 1:
        raise StudyError(f"epochs must be at least 1, got {epochs}")
    recorded = read_csv(metrics)[:epochs]
    if len(recorded) < epochs:
        raise StudyError(f"{run} has {len(recorded)} epoch(s) in metrics.csv; asked to reproduce {epochs}")
    info = json.loads(info_file.read_text())
    try:
        config = Config.from_dict(info["config"])
    except ConfigError as exc:
        raise StudyError(f"the current code cannot read {run}'s config: {exc}") from exc
    filled = sorted(set(config.to_dict()) - set(info["config"]))  # fields the run predates: today's defaults
    runtime = Runtime(**info.get("runtime", {}))
    import torch._dynamo

    # Compile afresh, as the run's own process did: a previous check's compiled frames count against torch's
    # recompile limit, and past it torch runs them eagerly, which rounds differently.
    torch._dynamo.reset()
    until = epochs * config.steps_per_epoch
    how = {} if keep is None else _continue(Path(keep), run, info, config, until)
    with tempfile.TemporaryDirectory(prefix="qcsane-reproduce-") as tmp:
        agent = QCSANE(info["env"]["env_id"], config, runtime)
        where = Path(keep) if keep is not None else Path(tmp) / "run"
        agent.learn(until=until, run_dir=where, tensorboard=False, snapshots=snapshots, **how)
        assert agent.trainer is not None
        now = list(agent.trainer.rows)
    result = {
        "run_commit": info.get("git_commit"),
        "commit": git_commit(),
        "cpu": cpu_model(),
        "epochs": epochs,
        "runtime": info.get("runtime", {}),
        "defaults_filled": filled,
        "kept": None if keep is None else str(Path(keep).resolve()),
        **compare_rows(recorded, now),
    }
    atomic_write_json(run / RESULT, result)
    return result


def _continue(keep: Path, run: Path, info: dict[str, Any], config: Config, until: int) -> dict[str, Any]:
    """How to train into ``keep``: anew when it is empty or absent; from its checkpoint when it holds an earlier
    ``--keep`` retrain of this run (same environment and config; an interrupted one, or fewer epochs); anew over it
    when that retrain stopped before its first checkpoint. Any other folder is refused: nothing of it is touched."""
    if keep.resolve() == run.resolve():
        raise StudyError(f"--keep {keep} is the run itself: --keep trains into a new directory")
    if not keep.exists() or not any(keep.iterdir()):
        return {}
    refuse = f"{keep} exists and is not empty"
    try:
        kept = json.loads((keep / rundir.CONFIG).read_text())
        same = kept["env"]["env_id"] == info["env"]["env_id"] and type(config).from_dict(kept["config"]) == config
    except (OSError, ValueError, KeyError, TypeError, ConfigError):
        same = False
    if not same:
        raise StudyError(f"{refuse}, and holds no retrain of this run: --keep trains into a new directory")
    pointer = rundir.latest(keep)
    if pointer is None:
        return {"overwrite": True}  # a retrain of this run that never reached its first epoch's end
    if pointer.step > until:
        raise StudyError(f"{refuse}: its retrain of this run has {pointer.step} steps, more than the {until} asked")
    return {"resume": True}


def kind(result: dict[str, Any]) -> str:
    """'bit for bit', 'to rounding' (every relative difference at most ROUNDING) or 'differs'."""
    if result["bit_for_bit"]:
        return "bit for bit"
    return "to rounding" if max(result["largest_relative_difference"].values()) <= ROUNDING else "differs"


def verdict(result: dict[str, Any]) -> str:
    """One line: bit for bit, to rounding, or where and how far the retrained epochs differ."""
    head = f"epochs 1-{result['epochs']}" if result["epochs"] > 1 else "epoch 1"
    commit = (result.get("commit") or "uncommitted code")[:7]
    found = kind(result)
    kept = f"; the retrained run is in {result['kept']}" if result.get("kept") else ""
    if found == "bit for bit":
        return f"reproduced bit for bit at {commit} ({head}, {len(result['columns'])} columns){kept}"
    first = result["first_difference"]
    worst = ", ".join(f"{c} {v:.1e}" for c, v in list(result["largest_relative_difference"].items())[:3])
    where = f"first at step {first['step']}, {first['column']} {first['recorded']} recorded, {first['now']} now"
    if found == "to rounding":
        return f"reproduced to rounding at {commit} ({head}): largest relative differences {worst}; {where}{kept}"
    return f"not reproduced at {commit} ({head}): {where}; largest relative differences {worst}{kept}"


def _read(path: Path) -> dict[str, Any]:
    """A run's reproduce.json, refused with its path when it is not one (a bad file is not a bug)."""
    try:
        result = json.loads(path.read_text())
        kind(result), int(result["epochs"])
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise StudyError(
            f"{path}: not a result of qcsane reproduce ({type(exc).__name__}: {exc}); rerun it or remove the file"
        ) from exc
    return result


def summary(run_dirs: list[Path]) -> str:
    """The report's cell for a variant's runs: how many were checked, at which commit, and what was found."""
    found = [_read(d / RESULT) for d in run_dirs if (d / RESULT).exists()]
    if not found:
        return "not checked"
    commits = ", ".join(sorted({(r.get("commit") or "uncommitted")[:7] for r in found}))
    kinds = [kind(r) for r in found]
    epochs = ", ".join(str(e) for e in sorted({r["epochs"] for r in found}))
    text = (
        f"{len(found)} of {len(run_dirs)} checked at {commits} ({epochs} ep.): {kinds.count('bit for bit')} bit for bit"
    )
    if kinds.count("to rounding"):
        text += f", {kinds.count('to rounding')} to rounding (<= {ROUNDING:.0e})"
    differ = [r for r, k in zip(found, kinds) if k == "differs"]
    if differ:
        worst: dict[str, float] = {}
        for r in differ:
            for column, value in r["largest_relative_difference"].items():
                worst[column] = max(worst.get(column, 0.0), value)
        column = max(worst, key=worst.__getitem__)
        text += f", {len(differ)} differ (largest relative: {column} {worst[column]:.1e})"
    return text
