"""Trained agents kept in the repository, as rl-baselines3-zoo keeps rl-trained-agents.

A zoo is a folder of entries ``<zoo>/<env>/<variant>/seed<N>/``, each written once as one
durable folder (:func:`qcsane.files.atomic_dir`) holding

* ``model.pt``: the run's model in a slim form: the actor ensemble, the critics, the
  observation normaliser, the selected agent, the config and the spaces; no optimiser state,
  no target critics and no replay buffer (what acting, attacking, exporting and the critic
  attack need, about a third of a run's model file);
* ``config.json`` and ``metrics.csv`` of the run, and ``evaluate.json`` where the run has one;
* ``entry.json``: where it came from (env, variant, seed, which model, its step, the commit);
* ``manifest.json``: the SHA-256 of each of those files.

Every command that takes a run directory takes an entry (:func:`resolve_model`), and every
read of an entry checks the manifest first, so a flipped byte is refused naming the file.
``<zoo>/index.json`` lists the entries with their bytes (rewritten by :func:`add`).

A run's snapshots (``models/``) do not outlive its machine, so a comparison at matched quality
(:mod:`qcsane.rundir.matched`) keeps its snapshot too: ``add(..., match=R)`` writes the snapshot
whose held-out return is nearest ``R`` as the entry ``<zoo>/<env>/<variant>/seed<N>-matched/``,
whose ``entry.json`` records what matched; a study of that entry records it as ``--match`` does.
"""

from __future__ import annotations

import io
import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import torch

from qcsane.errors import CorruptFileError, ModelError, StudyError
from qcsane.files import (
    MANIFEST,
    atomic_dir,
    atomic_write_json,
    file_sha256,
    fsync_dir,
    json_bytes,
    sealed,
    unseal,
    verify_dir,
)
from qcsane.rundir.layout import CONFIG, METRICS, MODEL_BEST, MODEL_LAST
from qcsane.rundir.matched import MATCHED, nearest_snapshot

ENTRY = "entry.json"
"""An entry's record of its origin; its presence (with ``manifest.json``) makes a folder a zoo entry."""
MODEL = "model.pt"
INDEX = "index.json"
EVALUATE = "evaluate.json"
KEPT = (CONFIG, METRICS, EVALUATE)
"""The run's small files an entry keeps beside its model (``evaluate.json`` when the run has one)."""
WHICH = {"best": MODEL_BEST, "last": MODEL_LAST}
MATCHED_SUFFIX = f"-{MATCHED}"
"""A matched snapshot's entry is its run's entry folder name with this suffix: a sibling, so replacing
either entry never touches the other."""
TRAINING_ONLY = ("critic_target", "actor_opt", "critic_opt", "alpha_opt")
"""What a slim model leaves out: needed to keep training exactly, not to act, attack or export. Loading one
(:meth:`qcsane.model.Model.load`) gives target critics equal to the critics and fresh optimisers: training on
from it is a new start of the optimisers, not a resume."""


def is_entry(path: str | Path) -> bool:
    """Whether ``path`` is a zoo entry (a folder with ``entry.json`` and ``manifest.json``)."""
    path = Path(path)
    return (path / ENTRY).is_file() and (path / MANIFEST).is_file()


def resolve_model(target: str | Path, which: str = "best") -> tuple[Path, Path]:
    """(model file, folder the outputs go to) for a run directory, a zoo entry or a model file.

    A zoo entry is checked against its manifest first (a damaged file is refused naming it); it
    holds one model, so ``which`` does not apply to it.
    """
    path = Path(target)
    if is_entry(path):
        verify_dir(path)
        return path / MODEL, path
    if path.is_dir():
        model = path / f"model_{which}.pt"
        if not model.exists():
            raise ModelError(f"run {path} has no model_{which}.pt (has it finished an epoch?)")
        return model, path
    if not path.exists():
        raise ModelError(f"no model at {path} (nor a run directory or zoo entry)")
    return path, path.parent


@dataclass(frozen=True)
class Added:
    """What :func:`add` did: the entry's folder, its model's bytes and whether it was already there."""

    path: Path
    model_bytes: int
    same: bool


def entry_path(zoo: Path, env_id: str, variant: str, seed: int, matched: bool = False) -> Path:
    return Path(zoo) / env_id / variant / f"seed{seed}{MATCHED_SUFFIX if matched else ''}"


def study_context(path: str | Path) -> dict[str, Any]:
    """What a study of ``path`` records beside its results: for a matched entry what matched (as ``--match``
    records it), otherwise nothing."""
    path = Path(path)
    if not is_entry(path):
        return {}
    record = json.loads((path / ENTRY).read_text())
    return {MATCHED: record[MATCHED]} if MATCHED in record else {}


def _run_facts(run_dir: Path) -> dict[str, Any]:
    try:
        return dict(json.loads((run_dir / CONFIG).read_text()))
    except FileNotFoundError:
        raise StudyError(f"{run_dir} has no {CONFIG}: not a run directory") from None
    except (OSError, ValueError, TypeError) as exc:
        raise StudyError(f"{run_dir / CONFIG} is unreadable ({exc})") from exc


def add(
    run_dir: str | Path,
    zoo: str | Path,
    variant: str | None = None,
    which: str = "best",
    replace: bool = False,
    match: float | None = None,
) -> Added:
    """Add the run's model (``which``: best or last) to ``zoo`` as a slim entry; ``variant`` defaults to the
    run directory's parent folder (a sweep's ``<env>/<variant>/seed<N>`` layout). With ``match``, the run's
    snapshot whose held-out return is nearest it, as the entry ``seed<N>-matched`` (``which`` does not apply).

    An entry that holds the same model is left as it is; one that holds another is refused unless
    ``replace``: the new entry is written whole beside it, then the old one is renamed aside and the new one
    into its place (a crash between the two renames leaves both, whole, beside the place: nothing is lost).
    """
    run_dir, zoo = Path(run_dir), Path(zoo)
    if which not in WHICH:
        raise StudyError(f"which must be one of {', '.join(WHICH)}; got {which!r}")
    matched: dict[str, Any] | None = None
    if match is None:
        source = run_dir / WHICH[which]
        if not source.is_file():
            raise StudyError(f"{run_dir} has no {WHICH[which]} (has it finished an epoch?)")
    else:
        source, matched = nearest_snapshot(run_dir, match)
    facts = _run_facts(run_dir)
    model, state = slim_model_bytes(source)
    env_id, seed = str(state["spec"]["env_id"]), int(state["config"]["seed"])
    variant = variant or run_dir.resolve().parent.name
    record = {
        "env": env_id,
        "variant": variant,
        "seed": seed,
        "model": which if matched is None else MATCHED,
        "steps_trained": state.get("steps_trained"),
        "updates": state.get("updates"),
        "selected": state["selected"],
        "source_sha256": file_sha256(source),
        "git_commit": facts.get("git_commit"),
        "model_bytes": len(model),
        **({} if matched is None else {MATCHED: matched}),
    }
    files: dict[str, Any] = {MODEL: _bytes(model), ENTRY: _bytes(json_bytes(record))}
    files.update({name: _bytes((run_dir / name).read_bytes()) for name in KEPT if (run_dir / name).is_file()})
    path = entry_path(zoo, env_id, variant, seed, matched is not None)
    if is_entry(path):
        verify_dir(path)
        old = json.loads((path / ENTRY).read_text())
        if old.get("source_sha256") == record["source_sha256"]:
            return Added(path, len(model), same=True)
        if not replace:
            raise StudyError(
                f"{path} holds another model (of step {old.get('steps_trained')}, commit {old.get('git_commit')}); "
                "pass --replace to replace it"
            )
    elif path.exists():
        raise StudyError(f"{path} exists and is not a zoo entry")
    if path.exists():
        fresh = Path(tempfile.mkdtemp(prefix=f".{path.name}.new.", dir=path.parent))
        fresh.rmdir()
        atomic_dir(fresh, files)
        stale = path.with_name(f".{path.name}.old.tmp")
        path.rename(stale)
        fresh.rename(path)
        fsync_dir(path.parent)
        shutil.rmtree(stale)
    else:
        atomic_dir(path, files)
    write_index(zoo)
    return Added(path, len(model), same=False)


def slim_model_bytes(path: Path) -> tuple[bytes, dict[str, Any]]:
    """A model file's slim form (sealed bytes, and its state): :data:`TRAINING_ONLY` left out, ``slim`` set."""
    try:
        state = torch.load(io.BytesIO(unseal(path)), map_location="cpu", weights_only=False)
        slim: dict[str, Any] = {k: v for k, v in state.items() if k not in TRAINING_ONLY}
        slim["slim"] = True
        str(slim["spec"]["env_id"]), int(slim["config"]["seed"])  # what an entry's place is made of
    except CorruptFileError:
        raise
    except Exception as exc:  # not a torch file, not a model's state
        raise ModelError(f"{path} is not a readable qcsane model: {exc}") from exc
    buf = io.BytesIO()
    torch.save(slim, buf)
    return sealed(buf.getvalue()), slim


def _bytes(data: bytes) -> Any:
    def write(fh: BinaryIO) -> None:
        fh.write(data)

    return write


def entries(zoo: str | Path) -> list[Path]:
    """Every entry of ``zoo``, sorted."""
    zoo = Path(zoo)
    if not zoo.is_dir():
        raise StudyError(f"no zoo at {zoo}")
    return sorted(p.parent for p in zoo.glob(f"*/*/*/{ENTRY}") if is_entry(p.parent))


def describe(path: Path) -> dict[str, Any]:
    """An entry's record with its folder's bytes and, where it was evaluated, the held-out mean return."""
    record = dict(json.loads((path / ENTRY).read_text()))
    record["bytes"] = sum(p.stat().st_size for p in path.iterdir() if p.is_file())
    evaluate = path / EVALUATE
    if evaluate.is_file():
        done = json.loads(evaluate.read_text())
        returns = done["returns"][done["selected"]]
        record["evaluate_return"] = sum(returns) / len(returns)
    return record


def write_index(zoo: str | Path) -> Path:
    """``<zoo>/index.json``: every entry (relative path, origin, bytes) and the totals."""
    zoo = Path(zoo)
    rows = [{"path": str(p.relative_to(zoo)), **describe(p)} for p in entries(zoo)]
    total = {"entries": len(rows), "bytes": sum(r["bytes"] for r in rows)}
    return atomic_write_json(zoo / INDEX, {"total": total, "entries": rows})


def verify(zoo: str | Path) -> list[Path]:
    """Check every entry of ``zoo`` against its manifest (the first damaged file raises); the entries checked."""
    found = entries(zoo)
    for path in found:
        verify_dir(path)
    return found
