"""``qcsane plot pareto``: return kept against the energy ratio with weight reads, one point per measured model."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from qcsane.cli import main
from qcsane.errors import StudyError
from qcsane.files import read_csv
from qcsane.studies.analysis.energy_front import find_points, front, kept
from tests.test_report import fake_run

PNG = b"\x89PNG"


def energy(folder: Path, step: int | None, ratio_reads: float, env: str = "Hopper-v5") -> None:
    """An energy.json as qcsane energy writes it, with the fields the figure reads."""
    folder.mkdir(parents=True, exist_ok=True)
    totals = {
        "sops_per_action": 1000.0 / ratio_reads,
        "mlp_macs_per_action": 1000.0,
        "ratio": 3 * ratio_reads,
        "ratios_with_memory": {"mlp_with_neurons": ratio_reads},
    }
    (folder / "energy.json").write_text(json.dumps({"env_id": env, "steps_trained": step, "totals": totals}))


@pytest.fixture
def study(tmp_path) -> tuple[Path, Path]:
    """A 200-step run per seed measured at steps 100 and 200 (the baseline), and a penalised sweep at 100 steps."""
    off, sparse = tmp_path / "off", tmp_path / "sparse"
    for seed, returns in enumerate([[80.0, 120.0], [100.0, 140.0], [120.0, 130.0]]):
        run = off / "Hopper-v5" / "qc-sane" / f"seed{seed}"
        fake_run(run, "qc-sane", seed, returns)
        energy(run / "step000100", 100, 0.8)
        energy(run, 200, 0.7)
    for seed, (ret, ratio) in enumerate([(95.0, 2.5), (50.0, 1.0), (99.0, 1.5)]):
        run = sparse / "Hopper-v5" / "qc-sane" / "firing_weight=10.0" / f"seed{seed}"
        fake_run(run, "qc-sane", seed, [ret])
        energy(run, 100, ratio)
    return off, sparse


def test_points_pair_each_models_energy_with_its_runs_return_at_the_step_measured(study) -> None:
    off, sparse = study
    points, other = find_points([sparse, off], "eval_return_heldout", step=100)
    assert other == 3  # the baseline runs' final models, measured at step 200
    assert [(p.group, p.seed, p.ret) for p in points][-3:] == [
        ("qc-sane", 0, 80.0),
        ("qc-sane", 1, 100.0),
        ("qc-sane", 2, 120.0),
    ]
    shares = kept(points)  # over the baseline's median at step 100: 100
    assert shares == pytest.approx([0.95, 0.50, 0.99, 0.80, 1.00, 1.20])
    assert points[0].sops_per_mac == pytest.approx(0.4) and points[0].ratio_reads == 2.5
    # the front: (2.5, 0.95) is the cheapest, (1.5, 0.99) is beaten by nothing on both, (0.8, 1.2) is the best return
    assert front([p.ratio_reads for p in points], shares) == [True, False, True, False, False, True]
    everything, _ = find_points([off], "eval_return_heldout")
    assert sorted(p.step for p in everything) == [100, 100, 100, 200, 200, 200]


def test_the_pareto_command_writes_the_figure_and_its_points(study, tmp_path, capsys) -> None:
    off, sparse = study
    out = tmp_path / "fig" / "pareto.png"
    out.parent.mkdir()
    assert main(["plot", "pareto", str(sparse), str(off), "--step", "100", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "6 models, 3 on the front" in said and "reached by 1" in said and "3 measured at other steps" in said
    assert out.read_bytes()[:4] == PNG
    rows = read_csv(out.with_suffix(".csv"))
    assert [float(r["kept"]) for r in rows][:3] == pytest.approx([0.95, 0.5, 0.99])
    assert [r["front"] for r in rows] == ["True", "False", "True", "False", "False", "True"]


def test_what_the_figure_cannot_pair_is_refused_naming_it(study, tmp_path, capsys) -> None:
    off, sparse = study
    out = str(tmp_path / "p.png")
    assert main(["plot", "pareto", str(sparse), "--step", "100", "--out", out]) == 2
    assert "no unregularised run of qc-sane" in capsys.readouterr().err
    assert main(["plot", "pareto", str(sparse), str(off), "--step", "300", "--out", out]) == 2
    assert "was measured at step 300" in capsys.readouterr().err
    energy(sparse / "Hopper-v5" / "qc-sane" / "firing_weight=10.0" / "seed0", 150, 2.0)
    with pytest.raises(StudyError, match="has no test round at step 150"):
        find_points([sparse], "eval_return_heldout")
    energy(sparse / "Hopper-v5" / "qc-sane" / "firing_weight=10.0" / "seed0", None, 2.0)
    with pytest.raises(StudyError, match="does not say which step it measured"):
        find_points([sparse], "eval_return_heldout")
    energy(sparse / "Hopper-v5" / "qc-sane" / "firing_weight=10.0" / "seed0", 100, 2.0, env="Walker2d-v5")
    with pytest.raises(StudyError, match="one environment per figure"):
        find_points([sparse], "eval_return_heldout")
    stray = tmp_path / "stray"
    energy(stray / "seed0", 100, 1.0)
    with pytest.raises(StudyError, match="no metrics.csv"):
        find_points([stray], "eval_return_heldout")
    assert main(["plot", "pareto", str(off), "--out", str(tmp_path / "p.svg")]) == 2
