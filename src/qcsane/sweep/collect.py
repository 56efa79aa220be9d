"""``qcsane sweep collect SPEC DEST``: what a repository keeps of a sweep.

A done trial's small files (its settings, metrics, trial record, the studies' results and their
plots, the checkpoint pointer that names the commits) are copied into DEST with the spec's
layout, ``DEST/<env>/<variant>/seed<N>/...``, so ``qcsane report DEST`` reads them as it reads
the runs. Models, snapshots, checkpoints (buffer and state), TensorBoard logs and the lock and
lease are left behind: they are megabytes per trial, and the figures of a study are
recomputed from the small files alone. Trials that are not done are left out and named.

Each file is written durably (:func:`qcsane.files.atomic_write_bytes`) and only when it is new
or differs, so collecting again after more trials finish copies only theirs; a file whose
copy in DEST differs is replaced (the run directory is the record) and reported as updated,
and nothing in DEST is ever deleted. With ``zoo``, each done trial's best model is also added to
that trained-agent folder (:mod:`qcsane.rundir.zoo`), an entry that holds it already left as it is;
a trial the zoo refuses (another model in its entry) is named with the reason, and the rest go on.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from qcsane.errors import StudyError
from qcsane.files import atomic_write_bytes, is_tmp
from qcsane.rundir import zoo as zoo_folder
from qcsane.rundir.layout import MODEL_BEST, SNAPSHOTS, is_checkpoint
from qcsane.sweep.spec import Spec, Trial
from qcsane.sweep.trial import trial_status

KEPT = (".json", ".csv", ".jsonl", ".png")
"""Suffixes of the files kept: results, records and plots."""
LEFT_DIRS = (SNAPSHOTS, "tensorboard")
"""Folders never kept (with every ``checkpoint_<step>`` folder)."""


@dataclass
class Collected:
    """What one ``collect`` did: files (relative to DEST) new, replaced, already equal; trials not done."""

    new: list[str] = field(default_factory=list)
    updated: list[str] = field(default_factory=list)
    same: list[str] = field(default_factory=list)
    not_done: list[tuple[str, str]] = field(default_factory=list)
    zoo: list[zoo_folder.Added] = field(default_factory=list)
    zoo_kept: list[str] = field(default_factory=list)
    """Trials whose models are not in their run directory (its small files alone came back, e.g. from a
    repository) and whose zoo entry exists: left as they are."""
    zoo_refused: list[tuple[str, str]] = field(default_factory=list)
    """Trials whose model the zoo would not take, and why (another model in its entry, no model): one trial's
    problem is reported, never the end of the collection."""


def small_files(run_dir: Path) -> list[Path]:
    """The files of ``run_dir`` a repository keeps, relative to it, sorted."""
    kept = []
    for path in sorted(run_dir.rglob("*")):
        rel = path.relative_to(run_dir)
        top = rel.parts[0]
        if top in LEFT_DIRS or (len(rel.parts) > 1 and is_checkpoint(run_dir / top)):
            continue
        if path.is_file() and not path.is_symlink() and path.suffix in KEPT and not is_tmp(path.name):
            kept.append(rel)
    return kept


def collect(spec: Spec, dest: str | Path, zoo: str | Path | None = None) -> Collected:
    """Copy every done trial's small files from ``spec.out`` into ``dest``, and with ``zoo`` its best model into
    that folder (see the module)."""
    dest = Path(dest)
    if dest.resolve() == spec.out.resolve():
        raise ValueError(f"{dest} is the sweep's own directory: collect copies out of it")
    if dest.exists() and not dest.is_dir():
        raise ValueError(f"{dest} is a file, not a folder to copy the trials into")
    done = Collected()
    for trial in spec.trials():
        status, _ = trial_status(spec, trial)
        if status != "done":
            done.not_done.append((trial.dir, status))
            continue
        run_dir = spec.out / trial.dir
        for rel in small_files(run_dir):
            data = (run_dir / rel).read_bytes()
            target = dest / trial.dir / rel
            name = str(Path(trial.dir) / rel)
            if target.is_file() and target.read_bytes() == data:
                done.same.append(name)
                continue
            (done.updated if target.exists() else done.new).append(name)
            target.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(target, data)
        if zoo is not None:
            _to_zoo(done, trial, run_dir, Path(zoo))
    return done


def _to_zoo(done: Collected, trial: Trial, run_dir: Path, zoo: Path) -> None:
    entry = zoo_folder.entry_path(zoo, trial.env, trial.variant, int(trial.config["seed"]))
    if not (run_dir / MODEL_BEST).exists() and zoo_folder.is_entry(entry):
        done.zoo_kept.append(trial.dir)
        return
    try:
        done.zoo.append(zoo_folder.add(run_dir, zoo, variant=trial.variant))
    except StudyError as exc:
        done.zoo_refused.append((trial.dir, str(exc)))
