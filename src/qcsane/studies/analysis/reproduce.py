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
across its threshold. The run's ``config.json`` records the hardware that trained it (:mod:`qcsane.hardware`:
the CPU and the instruction set of each kernel family); where the reproducing machine's kernels differ, the
verdict says so ("hardware differs": bit-for-bit equality is not expected there) and sets the size of the
difference beside the seed-to-seed spread of the same column (the sample std over the run's sibling seeds,
``<variant>/seed<N>``), instead of "not reproduced" alone. A run recorded in portable mode is retrained in
portable mode (``QCSANE_PORTABLE=1``, :mod:`qcsane.portable`), where kernels of every x86-64 kind are AVX2's.
The verdict is written to ``RUN/reproduce.json`` (with the commit and hardware that checked it) and
``qcsane report`` lists it beside the runs' commits.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qcsane import hardware, rundir
from qcsane.errors import ConfigError, StudyError
from qcsane.files import atomic_write_json, git_commit, read_csv
from qcsane.studies.analysis.aggregate import parse_number

if TYPE_CHECKING:
    from qcsane.config import Config

RESULT = "reproduce.json"
"""The verdict, in the run directory."""
WALL_CLOCK = {"time_s", "fps"}
"""Columns that measure the machine, not the training: never compared."""
COUNTERS = {"step", "epoch"}
"""Columns that count, not measure: equal by construction, so they alone are nothing compared."""
ROUNDING = 1e-6
"""Differences no larger than this (relative; a float32 ulp is 6e-8) are rounding of a logged mean, not another
training. Anything that changes one action moves an epoch's returns and losses by 1e-3 and more: a change of
the code, or a last-bit difference that carries a spiking neuron across its threshold."""


def compare_rows(recorded: list[dict[str, str]], now: list[dict[str, Any]]) -> dict[str, Any]:
    """Every column both have but the wall clock, row by row: equal, the first difference, the largest
    relative difference per column (|now - recorded| / max(|recorded|, 1e-12); NaN equal to NaN)."""
    columns = [c for c in recorded[0] if now and c in now[0] and c not in WALL_CLOCK]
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
        "not_compared": sorted(set(recorded[0]) ^ set(now[0] if now else ())),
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
    total_steps = epochs * config.steps_per_epoch
    how = {} if keep is None else _continue(Path(keep), run, info, config, total_steps)
    with tempfile.TemporaryDirectory(prefix="qcsane-reproduce-") as tmp:
        agent = QCSANE(info["env"]["env_id"], config, runtime)
        where = Path(keep) if keep is not None else Path(tmp) / "run"
        trainer = agent.run(total_steps, where, tensorboard=False, snapshots=snapshots, **how)
        now = list(trainer.rows)
    here = hardware.identity(compiled=runtime.backend != "stacked")
    compared = compare_rows(recorded, now)
    result = {
        "run_commit": info.get("git_commit"),
        "commit": git_commit(),
        "cpu": hardware.describe(here),
        "hardware": here,
        "run_hardware": info.get("hardware"),
        "kernels_differ": hardware.kernel_differences(info.get("hardware"), here),
        "epochs": epochs,
        "runtime": info.get("runtime", {}),
        "defaults_filled": filled,
        "kept": None if keep is None else str(Path(keep).resolve()),
        **compared,
        "seed_spread": seed_spread(run, compared["first_difference"]),
    }
    atomic_write_json(run / RESULT, result)
    return result


def seed_spread(run: Path, first: dict[str, Any] | None) -> dict[str, Any] | None:
    """Where the retrain first differs: the sample std over the run's sibling seeds (``../seed<N>``) of that column
    at that step, and the difference in units of it (None without a difference or fewer than two seeds)."""
    from qcsane.studies.analysis.aggregate import sample_std

    if first is None:
        return None
    values = []
    for sibling in sorted(run.parent.glob("seed*")):
        rows = read_csv(sibling / rundir.METRICS) if (sibling / rundir.METRICS).exists() else []
        at = [r for r in rows if r.get("step") == first["step"] and first["column"] in r]
        value = parse_number(at[0][first["column"]]) if at else None
        if isinstance(value, float) and math.isfinite(value):
            values.append(value)
    if len(values) < 2:
        return None
    std = sample_std(values)
    gap = abs(float(parse_number(str(first["now"]))) - float(parse_number(str(first["recorded"]))))
    return {"seeds": len(values), "std": std, "difference_in_std": gap / std if std > 0 else math.inf}


def _continue(keep: Path, run: Path, info: dict[str, Any], config: Config, total_steps: int) -> dict[str, Any]:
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
    if pointer.step > total_steps:
        raise StudyError(
            f"{refuse}: its retrain of this run has {pointer.step} steps, more than the {total_steps} asked"
        )
    return {"resume": True}


def kind(result: dict[str, Any]) -> str:
    """'not compared' (no column both have), 'bit for bit', 'to rounding' (every relative difference at most
    ROUNDING), 'hardware differs' (other kernels trained it: bit for bit was not expected) or 'differs'."""
    if not set(result.get("columns", ["?"])) - COUNTERS or not result.get("rows", 1):
        return "not compared"
    if result["bit_for_bit"]:
        return "bit for bit"
    if max(result["largest_relative_difference"].values(), default=0.0) <= ROUNDING:
        return "to rounding"
    return "hardware differs" if result.get("kernels_differ") else "differs"


def verdict(result: dict[str, Any]) -> str:
    """One line: bit for bit, to rounding, or where and how far the retrained epochs differ."""
    head = f"epochs 1-{result['epochs']}" if result["epochs"] > 1 else "epoch 1"
    commit = (result.get("commit") or "uncommitted code")[:7]
    found = kind(result)
    kept = f"; the retrained run is in {result['kept']}" if result.get("kept") else ""
    if found == "not compared":
        return (
            f"nothing to compare at {commit} ({head}): the retrain and the recorded metrics.csv share no column "
            f"but the wall clock (recorded: {', '.join(result.get('not_compared', [])) or 'none'}){kept}"
        )
    if found == "bit for bit":
        return f"reproduced bit for bit at {commit} ({head}, {len(result['columns'])} columns){kept}"
    first = result["first_difference"]
    worst = ", ".join(f"{c} {v:.1e}" for c, v in list(result["largest_relative_difference"].items())[:3])
    where = f"first at step {first['step']}, {first['column']} {first['recorded']} recorded, {first['now']} now"
    if found == "to rounding":
        return f"reproduced to rounding at {commit} ({head}): largest relative differences {worst}; {where}{kept}"
    spread = result.get("seed_spread")
    size = (
        f"; that difference is {spread['difference_in_std']:.2f} sample std of the column over the run's "
        f"{spread['seeds']} seeds ({spread['std']:.3g})"
        if spread
        else ""
    )
    if found == "hardware differs":
        return (
            f"not bit for bit at {commit} ({head}), on other hardware: {'; '.join(result['kernels_differ'])}: "
            f"bit-for-bit equality is not expected; {where}; largest relative differences {worst}{size}{kept}"
        )
    return f"not reproduced at {commit} ({head}): {where}; largest relative differences {worst}{size}{kept}"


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
    for other, said in (("hardware differs", "on other hardware (not expected bit for bit)"), ("not compared", "")):
        if kinds.count(other):
            text += f", {kinds.count(other)} {said or other}"
    differ = [r for r, k in zip(found, kinds) if k == "differs"]  # same kernels, other numbers: the code
    if differ:
        worst: dict[str, float] = {}
        for r in differ:
            for column, value in r["largest_relative_difference"].items():
                worst[column] = max(worst.get(column, 0.0), value)
        column = max(worst, key=worst.__getitem__)
        text += f", {len(differ)} differ (largest relative: {column} {worst[column]:.1e})"
    return text
