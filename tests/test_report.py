"""Aggregation over seeds, the sweep report, the curves and agents figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from qcsane import Config
from qcsane.cli import main
from qcsane.files import read_csv, write_csv
from qcsane.studies.analysis import aggregate
from qcsane.studies.analysis.agents import RANDOM, visited_states
from qcsane.studies.analysis.report import build_report, latest_commands

PNG = b"\x89PNG"
FINAL = {"qc-sane": [1.0, 2.0, 3.0, 100.0], "sac": [10.0, 20.0]}


def fake_run(folder: Path, variant: str, seed: int, returns: list[float], heldout: bool = True, **config) -> None:
    """A run directory whose held-out returns are ``returns`` and whose published ones are 5 more."""
    folder.mkdir(parents=True)
    cfg = Config.preset(variant, seed=seed, **config).to_dict()
    info = {"config": cfg, "env": {"env_id": "Hopper-v5"}, "git_commit": "abc1234" + "0" * 33}
    (folder / "config.json").write_text(json.dumps(info))
    rows = [
        {"step": 100 * (i + 1), "time_s": 60.0 * (i + 1), "eval_return_selected": r + 5, "selected_agent": 0}
        | ({"eval_return_heldout": r} if heldout else {})
        for i, r in enumerate(returns)
    ]
    write_csv(folder / "metrics.csv", rows)


@pytest.fixture
def sweep(tmp_path) -> Path:
    root = tmp_path / "sweep"
    for variant, finals in FINAL.items():
        for seed, final in enumerate(finals):
            fake_run(root / "Hopper-v5" / variant / f"seed{seed}", variant, seed, [final / 2, final])
    return root


def test_statistics_over_seeds(sweep) -> None:
    runs = aggregate.find_runs(sweep)
    assert [(r.group, r.seed) for r in runs][:2] == [("qc-sane", 0), ("qc-sane", 1)] and len(runs) == 6
    s = aggregate.summary(FINAL["qc-sane"])
    assert s["mean"] == pytest.approx(26.5) and s["std"] == pytest.approx(
        np.std(FINAL["qc-sane"], ddof=1)
    )  # the sample std
    assert s["iqm"] == pytest.approx(2.5)  # the middle two of four: robust to the outlier
    assert s["ci_low"] <= s["mean"] <= s["ci_high"]
    # with 4 runs a percentile bootstrap of the IQM is the range: the range is what is reported, and named
    assert (s["iqm_low"], s["iqm_high"], s["iqm_interval"]) == (1.0, 100.0, "range")
    five = aggregate.summary([1.0, 2.0, 3.0, 4.0, 100.0])
    assert five["iqm_interval"] == "bootstrap" and 1.0 <= five["iqm_low"] <= five["iqm"] <= five["iqm_high"] < 100.0
    assert np.isnan(aggregate.summary(FINAL["sac"])["iqm"]) and np.isnan(aggregate.summary([1.0, 2.0])["ci_low"])
    rows = aggregate.curves(runs)
    last = [r for r in rows if r["variant"] == "qc-sane" and r["step"] == 200][0]
    assert last["mean"] == pytest.approx(26.5) and last["seeds"] == 4 and last["ci_low"] <= 26.5 <= last["ci_high"]
    assert np.isnan([r for r in rows if r["variant"] == "sac"][0]["ci_low"])  # two seeds: no interval
    with pytest.raises(aggregate.StudyError, match="metric 'nope' is not a column"):
        aggregate.curves(runs, "nope")


@pytest.mark.slow
def test_iqm_is_scipys_trimmed_mean() -> None:
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    for n in range(1, 12):
        x = rng.normal(size=n)
        assert aggregate.iqm(x) == pytest.approx(stats.trim_mean(x, 0.25), abs=1e-12)


@pytest.mark.slow
def test_report_tables_curves_and_sensitivity(sweep) -> None:
    sigmas = [0.5, 0.2]
    params = {"sigmas": sigmas, "seeds": 1, "episodes": 1, "dims": "all", "noise_space": "raw"}
    params |= {"agent": "selected", "model": "best"}
    for quantiles, base in (([0.1, 0.9], 100.0), ([0.1, 0.5, 0.9], 200.0)):
        folder = sweep / "Hopper-v5" / "qc-sane" / f"quantiles={'_'.join(map(str, quantiles))}" / "seed0"
        fake_run(folder, "qc-sane", 0, [base, base], quantiles=quantiles)
        summary = [{"agent": 0, "dim": -1, "sigma": 0.0, "mean": base, "std": 0.0, "n": 1}]
        summary += [
            {"agent": 0, "dim": d, "sigma": s, "mean": base - d - s, "std": 1.0, "n": 1} for d in (0, 1) for s in sigmas
        ]
        write_csv(folder / "robustness_summary.csv", summary)
        (folder / "robustness.json").write_text(json.dumps({"params": params, "selected": 0}))
    path = build_report(sweep)
    text = path.read_text()
    assert "| Hopper-v5 | qc-sane | 4 | 200 | 26.5 ± 49.0 |" in text and "n/a (n < 4)" in text  # sample std
    assert "| 2.5 (range 1.0 to 100.0) |" in text  # the IQM column of qc-sane: 4 seeds, the range
    assert "commits (runs)" in text and "| abc1234 |" in text  # every run's recorded commit
    assert "sensitivity to quantiles" in text
    cell = [r for r in read_csv(next(sweep.glob("sensitivity_*")) / "sensitivity.csv") if r["dim"] == "1"][0]
    assert float(cell["mean"]) == pytest.approx(150.0 - 1 - float(cell["sigma"])) and float(cell["std"]) == 50.0
    assert "## Robustness" in text and (sweep / "robustness_hopper_v5.png").read_bytes()[:4] == PNG
    assert (sweep / "curves.png").read_bytes()[:4] == PNG and len(read_csv(sweep / "curves.csv")) == 8


def test_report_and_plot_commands(sweep, tmp_path, capsys) -> None:
    assert main(["plot", "curves", str(sweep), "--out", str(tmp_path / "fig4.png")]) == 0
    assert (tmp_path / "fig4.png").read_bytes()[:4] == PNG and (tmp_path / "fig4.csv").exists()
    assert main(["report", str(sweep)]) == 0
    assert "qcsane plot curves" in (sweep / "commands.log").read_text()
    assert "qcsane plot curves" in (sweep / "report.md").read_text()
    assert main(["plot", "curves", str(sweep), "--out", str(tmp_path / "x.pdf")]) == 2
    assert main(["report", str(tmp_path / "empty")]) == 2
    assert "no sweep directory" in capsys.readouterr().err


@pytest.mark.slow
def test_report_compares_on_the_heldout_return_by_default(sweep) -> None:
    text = build_report(sweep).read_text()
    assert "Compared on: **held-out test return" in text and "`eval_return_heldout`" in text
    qc = next(r for r in read_csv(sweep / "returns.csv") if r["variant"] == "qc-sane")
    assert float(qc["final_mean"]) == pytest.approx(26.5) and float(qc["published_final_mean"]) == pytest.approx(31.5)
    text = build_report(sweep, metric="eval_return_selected").read_text()
    qc = next(r for r in read_csv(sweep / "returns.csv") if r["variant"] == "qc-sane")
    assert float(qc["final_mean"]) == pytest.approx(31.5) and "published_final_mean" not in qc
    assert "Compared on: **published test return" in text
    assert main(["report", str(sweep), "--metric", "published"]) == 0
    assert "Compared on: **published" in (sweep / "report.md").read_text()


def test_runs_without_the_heldout_return_are_refused_with_the_way_out(tmp_path) -> None:
    fake_run(tmp_path / "old" / "Hopper-v5" / "popsan" / "seed0", "popsan", 0, [1.0], heldout=False)
    with pytest.raises(aggregate.StudyError, match="log only the published one: use eval_return_selected"):
        build_report(tmp_path / "old")
    assert build_report(tmp_path / "old", metric="eval_return_selected").exists()


def test_probability_of_improvement_and_steps_to_a_target(sweep) -> None:
    assert aggregate.probability_of_improvement(np.array([1.0, 2.0, 3.0]), np.array([2.0, 2.0])) == 0.5
    assert aggregate.probability_of_improvement(np.array([5.0]), np.array([1.0, 2.0])) == 1.0
    low, high = aggregate.improvement_interval(np.arange(6.0), np.arange(6.0) + 2)
    assert 0 <= low <= aggregate.probability_of_improvement(np.arange(6.0), np.arange(6.0) + 2) <= high <= 1
    text = build_report(sweep, baseline="sac", target=10.0).read_text()
    qc = next(r for r in read_csv(sweep / "returns.csv") if r["variant"] == "qc-sane")
    # finals 1, 2, 3, 100 against 10, 20: only 100 beats them
    assert float(qc["poi"]) == pytest.approx(2 / 8) and "P(final > sac)" in text
    assert "| 0.25 (4 x 2 runs: no interval), p = 0.533 |" in text  # sac has 2 seeds: too few to resample
    assert float(qc["poi_p"]) == pytest.approx(8 / 15)  # 15 relabellings of 6 runs into 4 and 2

    # held-out returns per seed [final / 2, final] at steps 100, 200: only seed 3 reaches 10, at step 100
    assert "| never, never, never, 100 |" in text and "first step >= 10" in text
    with pytest.raises(aggregate.StudyError, match="baseline 'nope' is not a variant"):
        build_report(sweep, baseline="nope")


@pytest.mark.slow  # 5 s: the brute-force counts over every sign assignment
def test_the_permutation_p_is_exact_and_bounds_what_a_probability_of_one_says() -> None:
    # 4 against 4, fully separated: P = 1, and of the 70 relabellings 2 are as extreme (this one and its mirror)
    assert aggregate.permutation_p(np.arange(4.0) + 10, np.arange(4.0)) == pytest.approx(2 / 70)
    assert aggregate.permutation_p(np.arange(4.0), np.arange(4.0) + 10) == pytest.approx(2 / 70)
    assert aggregate.permutation_p(np.ones(3), np.ones(3)) == 1.0  # identical groups: nothing is extreme
    # against a brute-force count over the relabellings of a tied sample
    x, y = np.array([1.0, 2.0, 2.0, 5.0]), np.array([2.0, 3.0, 0.0])
    import itertools

    pooled, obs = np.concatenate([x, y]), abs(aggregate.probability_of_improvement(x, y) - 0.5)
    hits = [
        abs(aggregate.probability_of_improvement(pooled[list(c)], np.delete(pooled, list(c))) - 0.5) >= obs - 1e-12
        for c in itertools.combinations(range(7), 4)
    ]
    assert aggregate.permutation_p(x, y) == pytest.approx(np.mean(hits))
    rng = np.random.default_rng(1)  # too many relabellings to enumerate: a Monte-Carlo estimate of the same p
    big_x, big_y = rng.normal(0.3, 1, 30), rng.normal(0, 1, 30)
    assert 0 < aggregate.permutation_p(big_x, big_y) < 1


def test_curve_caption_claims_a_band_only_where_one_is_drawn(tmp_path) -> None:
    from qcsane.studies.figures.plots import curve_panels

    root = tmp_path / "s"
    for seed in range(3):
        fake_run(root / "Hopper-v5" / "qc-sane" / f"seed{seed}", "qc-sane", seed, [float(seed)])
    fake_run(root / "Hopper-v5" / "sac" / "seed0", "sac", 0, [1.0])
    rows = aggregate.curves(aggregate.find_runs(root))
    caption = curve_panels(rows, tmp_path / "a.png", "y")
    assert "band: 95% bootstrap interval" in caption and "none for sac: fewer than 3 seeds" in caption
    only_sac = [r for r in rows if r["variant"] == "sac"]
    caption = curve_panels(only_sac, tmp_path / "b.png", "y")
    assert "band" not in caption and "no interval" in caption
    assert (tmp_path / "b.png").read_bytes()[:4] == PNG
    undefined = [{**r, "mean": float("nan"), "ci_low": float("nan"), "ci_high": float("nan")} for r in only_sac]
    caption = curve_panels([r for r in rows if r["variant"] == "qc-sane"] + undefined, tmp_path / "c.png", "y")
    assert "not defined for sac (no value in any run)" in caption and "none for sac" not in caption


@pytest.mark.slow
def test_agents_figure_labels_each_visited_state_with_its_acting_agent(tmp_path, tiny_agent, capsys) -> None:
    agent = tiny_agent(n_agents=2, steps_per_epoch=100, epochs=3, start_steps=50, update_after=50, replay_size=150)
    run = tmp_path / "run"
    agent.learn(run_dir=run, tensorboard=False)
    states, steps, acting, _ = visited_states(run)
    assert sorted(steps.tolist()) == list(range(150, 300))  # the buffer wrapped: its last 150 steps
    selected = [int(r["selected_agent"]) for r in read_csv(run / "metrics.csv")]
    assert all(a == selected[s // 100 - 1] for s, a in zip(steps, acting))
    assert main(["plot", "agents", str(run), "--method", "pca", "--out", str(tmp_path / "a.png")]) == 0
    assert (tmp_path / "a.png").read_bytes()[:4] == PNG and "agent" in capsys.readouterr().out
    young = tiny_agent(steps_per_epoch=100, epochs=1, start_steps=50, update_after=50)
    young.learn(run_dir=tmp_path / "young", tensorboard=False)
    _, steps, acting, _ = visited_states(tmp_path / "young")
    assert (acting[steps < 50] == RANDOM).all() and (acting[steps >= 50] == 0).all()


def test_the_report_lists_each_command_once_at_its_latest_run() -> None:
    log = [
        "2026-01-01 10:00:00  qcsane report runs --baseline popsan",
        "2026-01-01 10:01:00  qcsane plot curves runs --metric logp",
        "",
        "2026-01-02 09:00:00  qcsane report runs --baseline popsan",
        "2026-01-02 09:00:05  qcsane report runs",
    ]
    assert latest_commands(log) == [
        "2026-01-01 10:01:00  qcsane plot curves runs --metric logp",
        "2026-01-02 09:00:00  qcsane report runs --baseline popsan",
        "2026-01-02 09:00:05  qcsane report runs",
    ]


def test_pairs_compare_two_variants_seed_by_seed(tmp_path, capsys) -> None:
    # all differences of one sign: 2 of the 2^m sign assignments are as extreme; opposite signs cancel
    assert aggregate.sign_flip_p(np.array([1.0, 2.0, 3.0, 4.0])) == pytest.approx(2 / 16)
    assert aggregate.sign_flip_p(np.array([-1.0, -2.0, -3.0, -4.0])) == pytest.approx(2 / 16)
    assert aggregate.sign_flip_p(np.array([5.0, -5.0])) == 1.0 and aggregate.sign_flip_p(np.zeros(3)) == 1.0
    import itertools  # against a brute-force count for mixed signs

    d = np.array([3.0, -1.0, 2.0, 0.5, -0.25])
    flips = [abs(np.mean(np.array(s) * d)) >= abs(d.mean()) - 1e-12 for s in itertools.product((1, -1), repeat=5)]
    assert aggregate.sign_flip_p(d) == pytest.approx(np.mean(flips))
    assert 0 < aggregate.sign_flip_p(np.arange(1.0, 21.0)) < 1e-4  # 2^20 assignments: the Monte-Carlo estimate
    # an exact p below 0.001 is printed with its digits, never as 0.000 (12 of 12 of one sign: 2 / 4096)
    assert aggregate.p_text(aggregate.sign_flip_p(np.arange(1.0, 13.0))) == "4.9e-04"
    assert aggregate.p_text(0.125) == "0.125" and aggregate.p_text(0.001) == "0.001"

    root = tmp_path / "sweep"
    finals = {"qc-sane": [10.0, 30.0, 50.0], "qc-sane-mse": [20.0, 25.0], "popsan-quantile": [1.0], "popsan": [4.0]}
    for variant, values in finals.items():
        for seed, final in enumerate(values):
            fake_run(root / "Hopper-v5" / variant / f"seed{seed}", variant, seed, [0.0, final])
    fake_run(root / "Hopper-v5" / "popsan-quantile" / "seed1", "popsan-quantile", 1, [0.0, 9.0])
    fake_run(root / "Hopper-v5" / "popsan" / "seed1", "popsan", 1, [2.0])  # still training: not paired
    pairs = [("qc-sane", "qc-sane-mse"), ("popsan-quantile", "popsan")]
    text = build_report(root, pairs=pairs).read_text()
    # seed 2 of qc-sane has no qc-sane-mse partner: it enters the unpaired P, not the paired differences
    assert "| Hopper-v5 | qc-sane against qc-sane-mse | 2 | -10.0, +5.0 | 1 of 2 | -2.5 | 1.000 |" in text
    assert "0.67 (3 x 2 runs: no interval), p = 0.800 |" in text  # P: 30 and 50 beat both, 10 neither: 4 of 6 pairs
    assert "| Hopper-v5 | popsan-quantile against popsan | 1 | -3.0 | 0 of 1 | -3.0 | 1.000 |" in text
    assert "| Hopper-v5 | every pair together | 3 | -10.0, +5.0, -3.0 | 1 of 3 | -2.7 | 0.750 | — |" in text
    pooled = [r for r in read_csv(root / "pairs.csv") if r["a"] == "every pair"][0]
    assert float(pooled["sign_flip_p"]) == pytest.approx(6 / 8)
    assert "## Pairs" not in build_report(root).read_text()  # only when asked for
    with pytest.raises(aggregate.StudyError, match="'sac' is not a variant"):
        build_report(root, pairs=[("qc-sane", "sac")])
    assert main(["report", str(root), "--pair", "qc-sane:qc-sane-mse", "--pair", "popsan-quantile:popsan"]) == 0
    assert "every pair together" in (root / "report.md").read_text()
    for bad in ("qc-sane", "qc-sane:", "qc-sane:qc-sane", "a:b:c"):
        assert main(["report", str(root), "--pair", bad]) == 2
        assert "a pair is two different variants as A:B" in capsys.readouterr().err


def test_the_attack_tables_take_the_median_model_and_compare_with_the_baseline_seed_against_seed(tmp_path) -> None:
    root = tmp_path / "sweep"
    grids = {"qc-sane": ([100.0, 200.0, 300.0], [50.0, 150.0, 240.0]), "popsan": ([400.0] * 3, [100.0, 200.0, 300.0])}
    for variant, (cleans, attacked) in grids.items():
        for seed, (clean, low) in enumerate(zip(cleans, attacked)):
            run = root / "Hopper-v5" / variant / f"seed{seed}"
            fake_run(run, variant, seed, [clean])
            cells = [{"method": "clean", "eps": 0.0, "mean_return": clean}]
            cells += [  # mad is the strongest; random search is weaker than PGD on its objective
                {"method": "mad", "eps": 0.1, "objective": "mad", "mean_return": low, "passes_per_action": 8}
                | {"zero_gradient_fraction": 0.25, "changed_fraction": 1.0, "git_commit": "f" * 40},
                {"method": "rs", "eps": 0.1, "objective": "mad", "mean_return": low + 1, "passes_per_action": 8},
            ]
            (run / "attack.json").write_text(json.dumps({"cells": cells, "strongest": []}))  # a whole grid
    text = build_report(root, baseline="popsan").read_text()
    assert "unfinished" not in text
    # the median model: qc-sane's strongest returns 50, 150, 240 (mean 146.7), its median clean return 200
    assert "| Hopper-v5 | qc-sane | 3 | fffffff, unrecorded | 200.0 | 150.0 (146.7; 75%; mad;" in text
    assert "### Against popsan" in text and "P(kept > popsan)" in text
    # returns 50, 150, 240 against 100, 200, 300: 3 of 9 pairs; kept 0.5, 0.75, 0.8 against 0.25, 0.5, 0.75:
    # 1 + 0.5 + 2.5 + 3 (ties count one half) of 9
    _, by_return = aggregate.improvement([50.0, 150.0, 240.0], [100.0, 200.0, 300.0])
    _, by_kept = aggregate.improvement([0.5, 0.75, 0.8], [0.25, 0.5, 0.75])
    assert by_return["poi"] == pytest.approx(3 / 9) and by_kept["poi"] == pytest.approx(7 / 9)
    row = next(line for line in text.splitlines() if line.startswith("| Hopper-v5 | qc-sane | 3 x 3 | 0.1 |"))
    assert f"| 0.33 [{by_return['poi_low']:.2f}, {by_return['poi_high']:.2f}], p = {by_return['poi_p']:.3f} |" in row
    assert row.endswith(f"| 0.78 [{by_kept['poi_low']:.2f}, {by_kept['poi_high']:.2f}], p = {by_kept['poi_p']:.3f} |")
    assert "| 0/3 (mad) |" in text  # rs never beat PGD on the mad objective
    assert "### Against" not in build_report(root).read_text()  # only with a baseline
    # an interrupted grid (its settings and the cells it reached, no result) is left out and named, never read as
    # a whole grid: its strongest attack would be that of the cells it reached
    interrupted = root / "Hopper-v5" / "qc-sane" / "seed0" / "attack.json"
    interrupted.write_text(json.dumps({"cells": json.loads(interrupted.read_text())["cells"][:2]}))
    text = build_report(root, baseline="popsan").read_text()
    assert (
        f"Left out, unfinished (an interrupted grid: the same `qcsane attack` command computes its missing "
        f"cells): {interrupted} (2 cells)." in text
    )
    assert "| Hopper-v5 | qc-sane | 2 | fffffff, unrecorded | 250.0 | 195.0 (195.0; 78%; mad;" in text


def test_holm_and_the_sample_std() -> None:
    # p 0.01, 0.04, 0.03: sorted times 3, 2, 1 = 0.03, 0.06, 0.04, made monotone: 0.03, 0.06, 0.06
    assert aggregate.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert aggregate.holm([0.5, 0.9]) == pytest.approx([1.0, 1.0]) and aggregate.holm([]) == []
    assert aggregate.sample_std([1.0, 2.0, 3.0, 4.0]) == pytest.approx(1.2909944)  # ddof 1, not 1.118 (ddof 0)
    assert np.isnan(aggregate.sample_std([5.0]))
    assert aggregate.sample_std(np.array([[1.0, 0.0], [3.0, 0.0]])) == pytest.approx([1.4142136, 0.0])


def test_primary_comparisons_are_holm_corrected_and_the_rest_marked_exploratory(sweep, capsys) -> None:
    from qcsane.studies.attacks.protocol import standard_eps

    eps = standard_eps("Hopper-v5")
    for variant, kept in (("qc-sane", [0.9, 0.8, 0.7, 0.6]), ("sac", [0.5, 0.4])):
        for seed, share in enumerate(kept):
            cells = [{"method": "clean", "eps": 0.0, "mean_return": 100.0}]
            cells += [{"method": m, "eps": eps, "mean_return": 100 * share + k} for k, m in enumerate(["critic", "rs"])]
            (sweep / "Hopper-v5" / variant / f"seed{seed}" / "attack.json").write_text(
                json.dumps({"cells": cells, "strongest": []})
            )
    assert (
        main(["report", str(sweep), "--baseline", "sac", "--primary", "qc-sane:sac", "--primary", "qc-sane:sac:kept"])
        == 0
    )
    text = (sweep / "report.md").read_text()
    assert "P(final > sac) [95% CI], permutation p (exploratory)" in text and "## Primary comparisons" in text
    assert "statistic: |P(X > Y) - 1/2|" in text and "mean ± the sample std (ddof 1)" in text
    rows = {r["comparison"]: r for r in read_csv(sweep / "primary.csv")}
    final, kept = rows["qc-sane:sac"], rows["qc-sane:sac:kept"]
    # finals 1, 2, 3, 100 against 10, 20: P = 2 / 8; kept 0.9..0.6 against 0.5, 0.4: P = 1, p = 2 / 15
    assert float(final["poi"]) == pytest.approx(0.25) and float(kept["poi"]) == 1.0
    assert float(kept["poi_p"]) == pytest.approx(2 / 15)
    ps = [float(final["poi_p"]), float(kept["poi_p"])]
    assert [float(final["p_holm"]), float(kept["p_holm"])] == pytest.approx(aggregate.holm(ps))
    assert main(["report", str(sweep), "--primary", "qc-sane"]) == 2
    assert "a primary comparison is A:B" in capsys.readouterr().err
    assert main(["report", str(sweep), "--primary", "qc-sane:popsan"]) == 2
    assert "'popsan' is not a variant" in capsys.readouterr().err


def test_the_report_names_the_cpu_kinds_a_comparison_mixes(sweep) -> None:
    for seed, flags in ((0, ["avx2"]), (1, ["avx2", "avx512f"])):
        config = sweep / "Hopper-v5" / "sac" / f"seed{seed}" / "config.json"
        info = json.loads(config.read_text())
        info["hardware"] = {"cpu": "AMD EPYC", "flags": flags}
        config.write_text(json.dumps(info))
    text = build_report(sweep).read_text()
    assert "| abc1234; 2 CPU kinds: AMD EPYC (avx2) / AMD EPYC (avx2, avx512f) |" in text
    assert "| abc1234 |" in text  # qc-sane's runs recorded no hardware: nothing claimed of them


def test_a_report_at_a_step_takes_each_runs_test_round_there_and_names_the_runs_without_one(tmp_path, capsys) -> None:
    root = tmp_path / "sweep"
    # a 300-step study: qc-sane seeds 0-1 done; sac seed 0 done, sac seed 1 still before step 200
    for seed, returns in enumerate([[1.0, 10.0, 50.0], [2.0, 20.0, 60.0]]):
        fake_run(root / "Hopper-v5" / "qc-sane" / f"seed{seed}", "qc-sane", seed, returns)
    fake_run(root / "Hopper-v5" / "sac" / "seed0", "sac", 0, [3.0, 30.0, 5.0])
    fake_run(root / "Hopper-v5" / "sac" / "seed1", "sac", 1, [4.0])
    (root / "Hopper-v5" / "sac" / "seed0" / "evaluate.json").write_text(
        json.dumps({"mean": [999.0], "selected": 0, "params": {"episodes": 3}})
    )
    at, missing = aggregate.as_of(aggregate.find_runs(root), 200)
    assert [r.rows[-1]["eval_return_heldout"] for r in at] == [10.0, 20.0, 30.0]
    assert [r.path.name for r in missing] == ["seed1"] and missing[0].group == "sac"
    assert main(["report", str(root), "--step", "200", "--primary", "qc-sane:sac", "--out", str(tmp_path / "a")]) == 0
    text = (tmp_path / "a" / "report.md").read_text()
    assert "**As of step 200**" in text and "Hopper-v5/sac/seed1 (last step 100)" in text
    rows = {r["variant"]: r for r in read_csv(tmp_path / "a" / "returns.csv")}
    assert float(rows["qc-sane"]["final_mean"]) == 15.0 and float(rows["sac"]["final_mean"]) == 30.0
    assert rows["sac"]["seeds"] == "1" and rows["sac"]["steps"] == "200"
    assert "999" not in text  # the evaluate study is of the final model, not the one at step 200
    first = read_csv(tmp_path / "a" / "primary.csv")[0]
    assert float(first["poi"]) == 0.0  # 10 and 20 against 30 at step 200; at the end 50 and 60 beat 5
    assert main(["report", str(root), "--out", str(tmp_path / "b"), "--primary", "qc-sane:sac"]) == 0
    assert float(read_csv(tmp_path / "b" / "primary.csv")[0]["poi"]) == 1.0
    assert "As of step" not in (tmp_path / "b" / "report.md").read_text()
    assert main(["report", str(root), "--step", "200", "--primary", "qc-sane:sac:kept"]) == 2
    assert "has no value at --step" in capsys.readouterr().err
    assert main(["report", str(root), "--step", "250"]) == 2
    assert "has a test round at step 250" in capsys.readouterr().err
    assert main(["report", str(root), "--step", "0"]) == 2
