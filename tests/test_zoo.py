"""The trained-agent folder: a slim entry acts, is evaluated, attacked and exported exactly as its run's model,
from a fresh copy without training; a flipped byte in any of its files is refused naming the file."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from qcsane.cli import main
from qcsane.files import MANIFEST
from qcsane.model import Model
from qcsane.rundir import zoo
from tests.test_cli import TRAIN
from tests.test_integrity import flip


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A tiny three-agent run laid out as a sweep's trial: <env>/<variant>/seed0, its epochs' models kept."""
    run = tmp_path_factory.mktemp("runs") / "InvertedPendulum-v5" / "qc-sane" / "seed0"
    train = [*TRAIN, "--out", str(run), "--no-progress", "--snapshots"]
    train[train.index("popsan")] = "qc-sane"
    assert main(train) == 0
    return run


def _outputs(model: Model, obs: np.ndarray) -> tuple[np.ndarray, ...]:
    """Every agent's action on the raw observations and the value the critic attack follows."""
    z = torch.as_tensor(model.normalizer.normalize(obs), dtype=torch.float32)
    policy, value = model.differentiable()
    with torch.no_grad():
        return model.act_all(np.stack([z.numpy()] * model.config.n_agents)), value(z, policy(z)).numpy()


def test_an_entry_is_the_runs_model_slim_and_a_fresh_copy_acts_alike(trained, tmp_path, capsys) -> None:
    box = tmp_path / "zoo"
    assert main(["zoo", "add", str(trained), "--zoo", str(box)]) == 0
    entry = box / "InvertedPendulum-v5" / "qc-sane" / "seed0"
    assert f"added: {entry}" in capsys.readouterr().out
    assert sorted(p.name for p in entry.iterdir()) == ["config.json", "entry.json", MANIFEST, "metrics.csv", "model.pt"]
    assert set(json.loads((entry / MANIFEST).read_text())) == {"config.json", "entry.json", "metrics.csv", "model.pt"}
    record = json.loads((entry / "entry.json").read_text())
    assert record["variant"] == "qc-sane" and record["seed"] == 0
    assert record["steps_trained"] == Model.load(trained).steps_trained and record["model"] == "best"
    full = (trained / "model_best.pt").stat().st_size
    assert record["model_bytes"] == (entry / "model.pt").stat().st_size < full / 2  # no optimisers, no targets
    index = json.loads((box / "index.json").read_text())
    assert index["total"]["entries"] == 1 and index["total"]["bytes"] == sum(f.stat().st_size for f in entry.iterdir())
    # a fresh clone: the zoo copied alone, nothing of the run
    clone = tmp_path / "clone"
    shutil.copytree(box, clone)
    copy = clone / entry.relative_to(box)
    original, slim = Model.load(trained, device="cpu"), Model.load(copy, device="cpu")
    obs = np.random.default_rng(0).normal(size=(7, original.spec.obs_dim)).astype(np.float32)
    for a, b in zip(_outputs(original, obs), _outputs(slim, obs)):
        np.testing.assert_array_equal(a, b)
    assert slim.selected == original.selected and slim.steps_trained == original.steps_trained
    for target, p in zip(slim.critic_target.parameters(), slim.critic.parameters()):
        assert torch.equal(target, p)  # the critic attack's value function is the critics
    # the same evaluation, on the entry and on the run
    capsys.readouterr()
    assert main(["evaluate", str(copy), "--episodes", "2", "--json"]) == 0
    on_entry = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert main(["evaluate", str(trained), "--episodes", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["returns"] == on_entry["returns"]
    # again: left as it is; another model: refused unless --replace, then swapped whole
    assert main(["zoo", "add", str(trained), "--zoo", str(box)]) == 0
    assert "already in the zoo" in capsys.readouterr().out
    other = tmp_path / "other"
    shutil.copytree(trained, other)
    changed = Model.load(other, device="cpu")
    with torch.no_grad():
        next(changed.actor.parameters()).add_(0.5)
    changed.save(other / "model_best.pt")
    assert main(["zoo", "add", str(other), "--zoo", str(box), "--variant", "qc-sane"]) == 2
    assert "holds another model" in capsys.readouterr().err
    assert main(["zoo", "add", str(other), "--zoo", str(box), "--variant", "qc-sane", "--replace"]) == 0
    assert json.loads((entry / "entry.json").read_text())["source_sha256"] != record["source_sha256"]
    assert not list(entry.parent.glob(".*")) and main(["zoo", "verify", str(box)]) == 0


def test_a_matched_snapshot_is_kept_beside_the_entry_and_its_studies_record_what_matched(
    trained, tmp_path, capsys
) -> None:
    import csv

    from qcsane.files import file_sha256
    from qcsane.rundir import snapshot

    rows = list(csv.DictReader((trained / "metrics.csv").open()))
    returns = {int(r["step"]): float(r["eval_return_heldout"]) for r in rows}
    step = min(returns)  # the first epoch's snapshot, by a target just off its return (not the best model's)
    box = tmp_path / "zoo"
    assert main(["zoo", "add", str(trained), "--zoo", str(box), "--match", "1", "--which", "last"]) == 2
    assert "give one" in capsys.readouterr().err
    assert main(["zoo", "add", str(trained), "--zoo", str(box), "--match", str(returns[step] + 1e-3)]) == 0
    entry = box / "InvertedPendulum-v5" / "qc-sane" / "seed0-matched"
    assert f"added: {entry}" in capsys.readouterr().out
    record = json.loads((entry / "entry.json").read_text())
    assert record["model"] == "matched" and record["steps_trained"] == step
    assert record["matched"] == {"target": returns[step] + 1e-3, "step": step, "eval_return_heldout": returns[step]}
    assert record["source_sha256"] == file_sha256(snapshot(trained, step))
    # the run's own entry beside it; replacing that one leaves the matched one whole
    assert main(["zoo", "add", str(trained), "--zoo", str(box)]) == 0
    assert main(["zoo", "add", str(trained), "--zoo", str(box), "--which", "last", "--replace"]) == 0
    capsys.readouterr()
    assert main(["zoo", "list", str(box)]) == 0
    listed = capsys.readouterr().out
    assert f"{entry}: step {step}" in listed and f"matched to {returns[step] + 1e-3:g}" in listed
    assert "2 entries" in listed and main(["zoo", "verify", str(box)]) == 0
    # an attack of the entry records what matched, as `attack RUN --match` does
    out = tmp_path / "matched"
    attack = ["attack", str(entry), "--eps", "0.05", "--method", "random", "--episodes", "1", "--out", str(out)]
    assert main(attack) == 0
    assert json.loads((out / "attack.json").read_text())["matched"] == record["matched"]
    zoo.verify(box)


@pytest.mark.parametrize("name", ["model.pt", "metrics.csv", "config.json", "entry.json"])
def test_a_flipped_byte_in_an_entry_is_refused_naming_the_file(trained, tmp_path, capsys, name) -> None:
    entry = zoo.add(trained, tmp_path / "zoo").path
    flip(entry / name)
    for argv in (["evaluate", str(entry), "--episodes", "1"], ["zoo", "verify", str(tmp_path / "zoo")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert f"{entry / name}: its content does not match the SHA-256" in err and len(err.splitlines()) == 1


@pytest.mark.slow
def test_attack_export_and_energy_run_on_an_entry_of_a_fresh_copy(trained, tmp_path, capsys) -> None:
    zoo.add(trained, tmp_path / "zoo")
    clone = tmp_path / "clone"
    shutil.copytree(tmp_path / "zoo", clone)
    entry = clone / "InvertedPendulum-v5" / "qc-sane" / "seed0"
    out = tmp_path / "results"
    attack = ["attack", str(entry), "--eps", "0.05", "--method", "random", "critic", "--episodes", "1", "--out"]
    assert main([*attack, str(out)]) == 0
    assert json.loads((out / "attack.json").read_text())["cells"]
    assert main(["export", str(entry), "--format", "onnx", "--out", str(tmp_path / "p.onnx"), "--verify"]) == 0
    assert main(["energy", str(entry), "--episodes", "1", "--out", str(out)]) == 0 and (out / "energy.json").exists()
    assert not (
        set(p.name for p in entry.iterdir()) - {"config.json", "entry.json", MANIFEST, "metrics.csv", "model.pt"}
    )
    zoo.verify(clone)  # the studies wrote elsewhere: the entry is as it was
