"""Adversarial observations and dynamics shifts: closed-form worst cases, the eps bound, and clean limits."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from qcsane.cli import main
from qcsane.errors import StudyError
from qcsane.evaluation import Episode, run_episodes
from qcsane.seeds import SeedStream, derive_seed
from qcsane.studies.attacks.methods import AttackSettings, attack_cell, perturb
from qcsane.studies.attacks.protocol import strongest
from qcsane.studies.paper.shifts import SHIFTS, shift_cell, shift_grid, shifted

W = torch.tensor([[0.5, -2.0, 1.0, -0.25]], dtype=torch.float64)  # one action, four observation dimensions


def linear(z: torch.Tensor) -> torch.Tensor:
    return z.to(torch.float64) @ W.T


def mad(z: np.ndarray, attacked: np.ndarray) -> float:
    """The MAD objective of the linear policy: (w . delta)^2; its maximum over the ball is (eps ||w||_1)^2."""
    return float((((attacked - z) @ W.numpy().T) ** 2).item())


@pytest.mark.parametrize("method, share", [("mad", 1.0), ("spsa", 0.9), ("rs", 0.9), ("random", None)])
def test_a_linear_policys_worst_perturbation_is_found_by_the_attacks_and_not_by_chance(method, share) -> None:
    eps, z = 0.1, np.array([[0.3, -1.0, 0.2, 2.0]])
    best = (eps * float(W.abs().sum())) ** 2
    found = [
        mad(z, perturb(method, z, eps, linear, None, AttackSettings(steps=10, samples=16), np.random.default_rng(s)))
        for s in range(5)
    ]
    if share is None:  # uniform in the ball: far from the corner in expectation
        assert np.mean(found) < 0.6 * best
    elif share == 1.0:  # the gradient attack: the corner eps * sign(w), exactly
        assert min(found) == pytest.approx(best, rel=1e-9), found
    else:  # gradient-free: to a tolerance
        assert min(found) >= share * best and max(found) <= best * (1 + 1e-9), found


def test_gradient_free_finds_what_the_gradient_attack_finds_on_a_smooth_policy() -> None:
    gen = torch.Generator().manual_seed(0)
    w1, w2 = (
        torch.randn(4, 16, generator=gen, dtype=torch.float64),
        torch.randn(16, 2, generator=gen, dtype=torch.float64),
    )

    def smooth(z: torch.Tensor) -> torch.Tensor:
        return torch.tanh(torch.tanh(z.to(torch.float64) @ w1) @ w2)

    z = np.random.default_rng(3).normal(size=(8, 4))
    settings, eps = AttackSettings(steps=20, samples=16), 0.1

    def value(attacked: np.ndarray) -> np.ndarray:
        zt, z0 = torch.as_tensor(attacked), torch.as_tensor(z)
        return ((smooth(zt) - smooth(z0)) ** 2).sum(-1).numpy()

    gradient = value(perturb("mad", z, eps, smooth, None, settings, np.random.default_rng(0)))
    free = value(perturb("spsa", z, eps, smooth, None, settings, np.random.default_rng(0)))
    assert np.all(gradient > 0) and free.sum() >= 0.95 * gradient.sum() and np.all(free >= 0.75 * gradient)


@pytest.mark.slow
def test_eps_bounds_every_attacked_observation_and_eps_zero_is_the_clean_return(tiny_agent) -> None:
    agent = tiny_agent("qc-sane", max_ep_len=40)
    settings = AttackSettings(steps=3, samples=4)
    functions = agent.differentiable(agent.selected)
    seeds = [derive_seed(1, SeedStream.EVALUATE, j) for j in range(2)]
    clean, _ = run_episodes(agent, agent.env_id, [Episode(agent.selected, s) for s in seeds], 40)
    for method in ("critic", "mad", "spsa", "random", "rs"):
        zero = attack_cell(agent, agent.env_id, method, 0.0, 2, 1, agent.selected, settings, functions)
        assert zero["returns"] == list(clean) and zero["max_abs_perturbation"] == 0.0
        cell = attack_cell(agent, agent.env_id, method, 0.05, 2, 1, agent.selected, settings, functions)
        assert 0 < cell["max_abs_perturbation"] <= 0.05 + 1e-6, (method, cell)  # + float32 rounding of z


def test_a_shift_of_one_is_the_clean_return_and_every_field_is_restored() -> None:
    import gymnasium as gym

    env = gym.make("Hopper-v5")
    model = env.unwrapped.model
    before = {name: getattr(model, field).copy() for name, (field, _) in SHIFTS.items()}
    with shifted(env, "mass", 1.5):
        assert np.allclose(model.body_mass, 1.5 * before["mass"])
    with pytest.raises(RuntimeError), shifted(env, "gain", 0.5):
        assert np.allclose(model.actuator_gear[:, 0], 0.5 * before["gain"][:, 0])
        raise RuntimeError("an episode fails")
    for name, (field, _) in SHIFTS.items():
        np.testing.assert_array_equal(getattr(model, field), before[name])


@pytest.mark.slow
def test_shift_cells_on_hopper(tiny_agent) -> None:
    agent = tiny_agent("sac", env="Hopper-v5", max_ep_len=60)
    rows = shift_grid(agent, "Hopper-v5", {"mass": [1.0, 0.5], "friction": [1.5]}, episodes=2, seed=0)
    assert [(r["shift"], r["factor"]) for r in rows] == [
        ("clean", 1.0),
        ("mass", 1.0),
        ("mass", 0.5),
        ("friction", 1.5),
    ]
    assert rows[1]["returns"] == rows[0]["returns"] and rows[1]["kept"] == 1.0
    assert rows[2]["returns"] != rows[0]["returns"]
    again = shift_cell(agent, "Hopper-v5", "mass", 1.0, 2, 0, agent.selected)
    assert again["returns"] == rows[0]["returns"]


@pytest.mark.slow
def test_action_noise_on_any_env_is_bounded_and_zero_noise_is_the_clean_return(tiny_agent) -> None:
    agent = tiny_agent("sac", env="Pendulum-v1", max_ep_len=30)  # not MuJoCo: action noise needs no model fields
    rows = shift_grid(agent, "Pendulum-v1", {"action_noise": [0.0, 0.5]}, episodes=2, seed=0)
    assert [(r["shift"], r["factor"]) for r in rows] == [("clean", 1.0), ("action_noise", 0.0), ("action_noise", 0.5)]
    assert rows[1]["returns"] == rows[0]["returns"] and rows[2]["returns"] != rows[0]["returns"]
    limit, seen = agent.spec.act_limit, {0.0: [], 0.5: []}
    for std in seen:
        episodes = [Episode(agent.selected, 7, noise_seed=3, action_noise=std)]
        run_episodes(agent, "Pendulum-v1", episodes, 30, observer=lambda j, z, a, *_, s=std: seen[s].append(a.copy()))
    noisy, clean = np.array(seen[0.5]), np.array(seen[0.0])
    assert np.all(np.abs(noisy) <= limit) and np.any(np.abs(noisy) == limit)  # clipped to the bound, which it reaches
    assert not np.allclose(noisy, clean)
    with pytest.raises(StudyError, match="action_noise needs standard deviations of at least 0"):
        shift_grid(agent, "Pendulum-v1", {"action_noise": [-0.1]}, episodes=1)


@pytest.mark.slow
def test_bad_input_is_refused_in_one_line(tiny_agent, tmp_path, capsys) -> None:
    z = np.zeros((1, 4))
    with pytest.raises(StudyError, match="eps must be at least 0"):
        perturb("mad", z, -0.1, linear, None, AttackSettings(), np.random.default_rng(0))
    with pytest.raises(StudyError, match="unknown attack 'fgsm'"):
        perturb("fgsm", z, 0.1, linear, None, AttackSettings(), np.random.default_rng(0))
    with pytest.raises(StudyError, match="the critic attack needs the model's critics"):
        perturb("critic", z, 0.1, linear, None, AttackSettings(), np.random.default_rng(0))
    agent = tiny_agent("sac", env="Pendulum-v1", max_ep_len=20)
    with pytest.raises(StudyError, match="needs a MuJoCo environment; Pendulum-v1 has no MuJoCo model"):
        shift_grid(agent, "Pendulum-v1", {"mass": [0.5]}, episodes=1)
    agent.save(tmp_path / "m.pt")
    for argv, message in (
        (["attack", str(tmp_path / "m.pt"), "--eps", "-0.1"], "eps needs values of at least 0"),
        (
            ["attack", str(tmp_path / "m.pt"), "--eps", "0.1", "--steps", "0"],
            "steps, samples, restarts and spsa_samples must be at least 1",
        ),
        (
            ["attack", str(tmp_path / "m.pt"), "--eps", "0.1", "--spsa-samples", "0"],
            "steps, samples, restarts and spsa_samples must be at least 1",
        ),
        (["attack", str(tmp_path / "m.pt"), "--eps", "big"], "eps must be numbers, 'standard' or"),
        (["attack", str(tmp_path / "m.pt"), "--eps", "standard"], "eps 'standard' has no value for"),
        (["shift", str(tmp_path / "m.pt"), "--mass", "0.5"], "needs a MuJoCo environment"),
        (["shift", str(tmp_path / "m.pt")], "give at least one shift"),
        (["attack", str(tmp_path / "m.pt"), "--agent", "1"], "agent must be in 0..0, got 1"),
        (["shift", str(tmp_path / "m.pt"), "--mass", "0.5", "--agent", "-1"], "agent must be in 0..0, got -1"),
    ):
        assert main([*argv, "--allow-untrained"]) == 2  # an untrained tiny model: the subject is the input
        lines = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("model ")]
        assert len(lines) == 1 and message in lines[0], lines


@pytest.mark.slow
def test_attack_command_writes_a_grid_and_a_rerun_computes_only_what_is_missing(tmp_path, capsys, tiny_agent) -> None:
    agent = tiny_agent("qc-sane", max_ep_len=30)
    agent.save(tmp_path / "m.pt")
    base = ["attack", str(tmp_path / "m.pt"), "--episodes", "2", "--steps", "2", "--samples", "2", "--json"]
    base.append("--allow-untrained")  # an untrained tiny model: the subject here is the grid's reuse
    assert main([*base, "--method", "random", "mad", "--eps", "0.05"]) == 0
    first = json.loads(capsys.readouterr().out)
    assert [(c["method"], c["eps"]) for c in first["cells"]] == [("clean", 0.0), ("random", 0.05), ("mad", 0.05)]
    assert first["settings"]["units"] == "normalised, l_inf" and (tmp_path / "attack.png").stat().st_size > 0
    assert main([*base, "--method", "random", "mad", "spsa", "--eps", "0.05"]) == 0
    second = json.loads(capsys.readouterr().out)
    assert second["cells"][:3] == first["cells"]  # kept, not recomputed
    assert [s["objective"] for s in second["strongest"]] == ["mad", "any"]
    assert second["strongest"][0]["gradient_free_return"] and second["masking"][0]["gradient_budget"] == 2
    assert all(c["changed_fraction"] is not None for c in second["cells"][1:])
    # spsa's probes are its cells' own setting: a rerun with others recomputes spsa alone, and a grid recorded
    # before the setting existed (no spsa_samples in its settings) is reused as well
    saved = json.loads((tmp_path / "attack.json").read_text())
    del saved["settings"]["spsa_samples"]
    saved["cells"][1]["mean_return"] = -12345.0  # a mark: a cell read back, not recomputed, keeps it
    (tmp_path / "attack.json").write_text(json.dumps(saved))
    assert main([*base, "--method", "random", "mad", "spsa", "--eps", "0.05", "--spsa-samples", "1"]) == 0
    probes = json.loads(capsys.readouterr().out)
    assert probes["cells"][1]["mean_return"] == -12345.0 and probes["cells"][2] == first["cells"][2]
    assert probes["settings"]["spsa_samples"] == 1
    assert (second["cells"][3]["passes_per_action"], probes["cells"][3]["passes_per_action"]) == (8, 4)
    assert main([*base, "--method", "random", "mad", "spsa", "--eps", "0.05"]) == 0  # back to 2: spsa again
    again = json.loads(capsys.readouterr().out)
    assert again["cells"][1]["mean_return"] == -12345.0 and again["cells"][3]["passes_per_action"] == 8
    assert again["cells"][3]["returns"] == second["cells"][3]["returns"]  # the same attack, recomputed alike
    assert main([*base, "--method", "spsa", "--eps", "0.05", "--spsa-samples", "1"]) == 0  # fewer methods: none lost
    fewer = json.loads(capsys.readouterr().out)
    assert [c["method"] for c in fewer["cells"]] == ["clean", "spsa", "random", "mad"]
    assert fewer["cells"][2]["mean_return"] == -12345.0 and fewer["cells"][1]["passes_per_action"] == 4
    assert fewer == json.loads((tmp_path / "attack.json").read_text())
    # the cells are the model's, by content: the same file retrained in place is another model, recomputed
    tiny_agent("qc-sane", max_ep_len=30, seed=1).save(tmp_path / "m.pt")
    assert main([*base, "--method", "random", "mad", "spsa", "--eps", "0.05"]) == 0
    third = json.loads(capsys.readouterr().out)
    assert third["settings"]["model_sha256"] != second["settings"]["model_sha256"]
    assert third["cells"][0]["returns"] != second["cells"][0]["returns"]


def test_a_gradient_that_is_zero_everywhere_is_reported_and_random_search_beats_it() -> None:
    """A piecewise-constant policy (as a spiking net whose perturbations flip no spike): PGD has no signal."""

    def steps(z: torch.Tensor) -> torch.Tensor:
        return torch.round(4 * z.to(torch.float64) @ W.T) / 4

    z = np.random.default_rng(0).normal(size=(16, 4))
    settings = AttackSettings(steps=5, samples=20, restarts=2)
    pgd_stats: dict[str, float] = {}
    rs_stats: dict[str, float] = {}
    perturb("mad", z, 0.2, steps, None, settings, np.random.default_rng(0), pgd_stats)
    perturb("rs", z, 0.2, steps, None, settings, np.random.default_rng(0), rs_stats)
    assert pgd_stats["states"] == 16 and pgd_stats["zero_gradient"] == 16  # every gradient was exactly zero
    assert "zero_gradient" not in rs_stats and rs_stats["changed"] > 12
    assert settings.passes("mad") == 10 and settings.passes("rs") == 20 and settings.passes("spsa") == 200
    from qcsane.studies.attacks.protocol import masking

    cells = [
        {"method": "mad", "eps": 0.2, "mean_return": 90.0, "passes_per_action": 10, "zero_gradient_fraction": 1.0},
        {"method": "rs", "eps": 0.2, "mean_return": 40.0, "passes_per_action": 8, "changed_fraction": 0.9},
        {"method": "spsa", "eps": 0.2, "mean_return": 10.0, "passes_per_action": 400},  # a larger budget: not counted
    ]
    for cell in cells:
        cell["objective"] = "mad"
    (check,) = masking(cells)
    assert check["gradient_free_stronger"] and check["gradient_free_return"] == 40.0
    assert check["zero_gradient_fraction"] == 1.0 and check["changed_fraction_rs"] == 0.9
    assert check["rs_beats_pgd"] and check["rs_objective"] == "mad"
    critic = {"method": "critic", "objective": "critic", "eps": 0.2, "mean_return": 20.0, "passes_per_action": 10}
    (check,) = masking([*cells, critic])  # a stronger gradient attack on another objective: rs still beats PGD
    assert not check["gradient_free_stronger"] and check["rs_beats_pgd"]
    cells[0]["mean_return"] = 30.0
    assert masking(cells)[0]["rs_beats_pgd"] is False


def test_restarts_never_do_worse_than_one_start() -> None:
    gen = torch.Generator().manual_seed(2)
    w1 = torch.randn(4, 32, generator=gen, dtype=torch.float64)

    def bumpy(zt: torch.Tensor) -> torch.Tensor:
        return torch.sin(3 * zt.to(torch.float64) @ w1).sum(-1, keepdim=True)

    z = np.random.default_rng(4).normal(size=(32, 4))
    clean = bumpy(torch.as_tensor(z))

    def found(restarts: int) -> np.ndarray:
        out = perturb("mad", z, 0.5, bumpy, None, AttackSettings(steps=5, restarts=restarts), np.random.default_rng(0))
        return ((bumpy(torch.as_tensor(out)) - clean) ** 2).sum(-1).numpy()

    one, four = found(1), found(4)
    assert np.all(four >= one - 1e-12) and four.sum() > one.sum()  # the first start is the one-start run's


def test_eps_relative_to_the_environments_standard_radius() -> None:
    from qcsane.studies.attacks.protocol import resolve_eps

    assert resolve_eps(["standard", "0.5x", 0.2, "0.3"], "HalfCheetah-v5") == pytest.approx([0.15, 0.075, 0.2, 0.3])
    assert resolve_eps(["standard"], "Hopper-v5") == [0.075] and resolve_eps(["2x"], "Walker2d-v5") == [0.1]
    with pytest.raises(StudyError, match="no value for Pendulum-v1"):
        resolve_eps(["standard"], "Pendulum-v1")
    with pytest.raises(StudyError, match="eps must be numbers"):
        resolve_eps(["much"], "Hopper-v5")


def test_the_field_protocol_sets_the_defaults_and_a_flag_wins() -> None:
    from qcsane.cli import build_parser
    from qcsane.cli.attack import attack_params
    from qcsane.studies.attacks.protocol import sarsa_scan, settings_of

    args = build_parser().parse_args(["attack", "run", "--protocol", "field", "--episodes", "50"])
    p = attack_params(args)
    assert (p["steps"], p["restarts"], p["samples"], p["episodes"]) == (20, 4, 80, 50)
    field = settings_of(p)  # the gradient-free attacks at PGD's budget: 20 steps x 4 restarts = 80 evaluations
    assert field.passes("mad") == field.passes("rs") == field.passes("spsa") == 80
    flagged = attack_params(build_parser().parse_args(["attack", "run", "--protocol", "field", "--spsa-samples", "5"]))
    assert settings_of(flagged).passes("spsa") == 200
    assert p["eps"] == ["0.5x", "standard", "1.5x"] and len(sarsa_scan(p)) == 4
    quick = attack_params(build_parser().parse_args(["attack", "run", "--sarsa-eps", "0.05"]))
    assert quick["sarsa_eps"] == 0.05 and quick["restarts"] == 1 and len(sarsa_scan(quick)) == 1
    assert quick["spsa_samples"] is None and settings_of(quick).passes("spsa") == 2 * 16 * 10  # the Hopper grids'


def test_spsa_samples_set_the_probes_alone() -> None:
    """spsa_samples k is spsa with k probe pairs, as samples k without it; rs keeps samples."""
    z = np.random.default_rng(5).normal(size=(6, 4))

    def run(method: str, settings: AttackSettings) -> np.ndarray:
        return perturb(method, z, 0.1, linear, None, settings, np.random.default_rng(1))

    own, shared = AttackSettings(steps=3, samples=9, spsa_samples=2), AttackSettings(steps=3, samples=2)
    assert np.array_equal(run("spsa", own), run("spsa", shared))
    assert not np.array_equal(run("spsa", own), run("spsa", AttackSettings(steps=3, samples=9)))
    assert np.array_equal(run("rs", own), run("rs", AttackSettings(steps=3, samples=9)))
    assert own.passes("spsa") == 12 and own.passes("rs") == 9 and shared.passes("spsa") == 12


def test_strongest_takes_the_lower_return_of_each_pair() -> None:
    rows = [
        {"method": "mad", "objective": "mad", "eps": 0.1, "mean_return": 50.0, "kept": 0.5},
        {"method": "spsa", "objective": "mad", "eps": 0.1, "mean_return": 30.0, "kept": 0.3},
        {"method": "critic", "objective": "critic", "eps": 0.1, "mean_return": 70.0, "kept": 0.7},
    ]
    out = strongest(rows)
    assert [(s["objective"], s["method"], s["mean_return"]) for s in out] == [
        ("mad", "spsa", 30.0),
        ("critic", "critic", 70.0),
        ("any", "spsa", 30.0),  # the strongest of the whole grid
    ]
    assert out[0]["gradient_return"] == 50.0 and out[0]["gradient_free_return"] == 30.0


@pytest.mark.slow
def test_a_sweep_runs_attacks_and_shifts_after_training(tmp_path, tiny_spec) -> None:
    from qcsane.sweep.runner import run_sweep
    from qcsane.sweep.spec import SpecError, load_spec

    studies = {
        "attack": {"eps": [0.05], "methods": ["random", "mad"], "episodes": 1, "steps": 2, "samples": 2},
        "shift": {"mass": [0.5], "friction": [], "gain": [], "action_noise": [0.2], "episodes": 1},
    }
    grid = {"variant": ["sac"], "seed": [0]}
    tiny_spec(tmp_path, base={"env": "InvertedPendulum-v5"}, grid=grid, studies=studies, snapshots=True)
    spec = load_spec(tmp_path / "sweep.yaml")
    (outcome,) = run_sweep(spec, workers=1)
    assert outcome.status == "done", outcome
    run = spec.out / spec.trials()[0].dir
    attack = json.loads((run / "attack.json").read_text())
    assert [(c["method"], c["eps"]) for c in attack["cells"]] == [("clean", 0.0), ("random", 0.05), ("mad", 0.05)]
    shift = json.loads((run / "shift.json").read_text())
    assert [(c["shift"], c["factor"]) for c in shift["cells"]] == [("clean", 1.0), ("mass", 0.5), ("action_noise", 0.2)]
    from qcsane.studies.analysis.report import build_report

    match = ["--match", "0", "--episodes", "1"]
    assert main(["attack", str(run), *match, "--method", "random", "--eps", "0.05", "--json"]) == 0
    assert main(["shift", str(run), *match, "--mass", "0.5", "--json"]) == 0
    matched = json.loads((run / "matched" / "attack.json").read_text())
    lowest = min(float(r["eval_return_heldout"]) for r in csv.DictReader((run / "metrics.csv").open()))
    assert matched["matched"]["eval_return_heldout"] == lowest and "models/model_" in matched["model"]
    assert json.loads((run / "matched" / "shift.json").read_text())["matched"] == matched["matched"]
    from qcsane.files import git_commit

    commit = git_commit()
    assert commit and {c["git_commit"] for c in attack["cells"] + shift["cells"]} == {commit}
    report = build_report(spec.out).read_text()
    assert report.count(f"| {commit[:7]} |") >= 3  # the attack, matched and shift tables name the cells' code
    assert "### At matched quality" in report
    assert "## Adversarial observations" in report and "eps 0.05: strongest" in report
    assert "## Dynamics shifts" in report and "mass x0.5" in report and "action noise 0.2" in report
    for figure in ("", "_random", "_mad"):  # the strongest attack, then one figure per attack
        assert (spec.out / f"attack_invertedpendulum_v5{figure}.png").stat().st_size > 0
    bad = {"attack": {"eps": [-1.0]}}
    (tmp_path / "bad").mkdir()
    tiny_spec(tmp_path / "bad", grid={"variant": ["sac"], "seed": [0]}, studies=bad)
    with pytest.raises(SpecError, match="studies.attack: eps needs values of at least 0"):
        load_spec(tmp_path / "bad" / "sweep.yaml")
    tiny_spec(tmp_path / "bad", grid={"variant": ["sac"], "seed": [0]}, studies={"attack": {"eps": ["standard"]}})
    with pytest.raises(SpecError, match="studies.attack: eps 'standard' has no value for Pendulum-v1"):
        load_spec(tmp_path / "bad" / "sweep.yaml")  # before any trial trains, not after


def test_the_matched_snapshot_is_the_one_nearest_the_target(tmp_path) -> None:
    from qcsane.rundir.matched import nearest_snapshot

    (tmp_path / "models").mkdir()
    lines = ["step,eval_return_heldout", "100,10.0", "200,50.0", "300,90.0", "400,"]
    (tmp_path / "metrics.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(StudyError, match="no snapshots"):
        nearest_snapshot(tmp_path, 40.0)
    for step in (100, 200, 400):  # no snapshot of step 300
        (tmp_path / "models" / f"model_{step:09d}.pt").touch()
    assert nearest_snapshot(tmp_path, 40.0)[1] == {"target": 40.0, "step": 200, "eval_return_heldout": 50.0}
    assert nearest_snapshot(tmp_path, 89.0)[1]["step"] == 200  # 300 is nearer but has no snapshot
    assert nearest_snapshot(tmp_path, 30.0)[1]["step"] == 100  # a tie: the earlier step
    assert main(["attack", str(tmp_path / "metrics.csv"), "--match", "5"]) == 2


@pytest.mark.slow
def test_a_shift_rerun_computes_only_the_missing_cells(tmp_path, capsys, tiny_agent, monkeypatch) -> None:
    import qcsane.studies.paper.shifts as shifts

    agent = tiny_agent("sac", max_ep_len=20)
    agent.save(tmp_path / "m.pt")
    base = ["shift", str(tmp_path / "m.pt"), "--episodes", "1", "--json", "--allow-untrained"]
    assert main([*base, "--mass", "0.5"]) == 0
    first = json.loads(capsys.readouterr().out)["cells"]
    computed = []
    original = shifts.shift_cell
    monkeypatch.setattr(
        shifts, "shift_cell", lambda m, e, name, f, *a: computed.append((name, f)) or original(m, e, name, f, *a)
    )
    assert main([*base, "--mass", "0.5", "--action-noise", "0.2"]) == 0
    second = json.loads(capsys.readouterr().out)["cells"]
    assert computed == [("action_noise", 0.2)] and second[:2] == first
    assert main([*base, "--seed", "1", "--mass", "0.5"]) == 0  # other reset seeds: every cell again
    assert computed[1:] == [("action_noise", 0.0), ("mass", 0.5)]


@pytest.mark.parametrize("method", ["random", "mad", "critic", "rs", "spsa"])
def test_a_batch_of_episodes_is_attacked_as_each_episode_alone(tiny_agent, method) -> None:
    """Episodes attacked together (one batched pass per step) get what each would get alone: row i draws
    from episode i's stream; the batch is only faster."""
    import torch

    agent = tiny_agent(max_ep_len=30)
    agent.to(torch.float64)
    policy, critic = agent.differentiable(agent.selected)
    z = np.random.default_rng(1).normal(size=(5, agent.spec.obs_dim))
    settings = AttackSettings(steps=4, samples=6, restarts=2)
    batched = perturb(method, z, 0.2, policy, critic, settings, [np.random.default_rng(100 + i) for i in range(5)])
    alone = [
        perturb(method, z[i : i + 1], 0.2, policy, critic, settings, np.random.default_rng(100 + i))[0]
        for i in range(5)
    ]
    np.testing.assert_allclose(batched, np.stack(alone), rtol=0, atol=1e-12)
    assert np.abs(batched - z).max() <= 0.2 + 1e-12 and not np.allclose(batched, z)
    with pytest.raises(StudyError, match="one generator per row"):
        perturb(method, z, 0.2, policy, critic, settings, [np.random.default_rng(0)] * 2)


def staircase(z: torch.Tensor) -> torch.Tensor:
    """Piecewise constant in z, two actions: candidates tie often, so the order a search keeps them in shows."""
    return torch.round(4 * z.to(torch.float64) @ torch.cat([W, W.flip(1)]).T) / 4


@pytest.mark.parametrize("method", ["mad", "critic", "rs", "spsa"])
@pytest.mark.parametrize("net", ["agent", "staircase"])
def test_the_batched_searches_are_the_plain_ones(tiny_agent, monkeypatch, method, net) -> None:
    """PGD's restarts, SPSA's probes and random search's vertices in one pass each give what the plain
    form (one candidate per pass) gives: the same draws, the same arithmetic, the first of equal values."""
    if net == "agent":
        agent = tiny_agent(max_ep_len=30)
        agent.to(torch.float64)
        policy, critic = agent.differentiable(agent.selected)
        z = np.random.default_rng(1).normal(size=(5, agent.spec.obs_dim))
    else:
        policy = staircase
        critic = lambda z, a: (a * torch.tensor([1.0, -0.5], dtype=a.dtype)).sum(-1)  # noqa: E731
        z = np.random.default_rng(1).normal(size=(5, 4))
    settings = AttackSettings(steps=4, samples=7, restarts=3)
    found = {}
    for form in ("plain", "batched"):
        monkeypatch.setenv("QCSANE_ATTACK_SEARCH", form)
        stats: dict[str, float] = {}
        rngs = [np.random.default_rng(100 + i) for i in range(5)]
        found[form] = perturb(method, z, 0.3, policy, critic, settings, rngs, stats), stats
    (plain, plain_stats), (batched, batched_stats) = found["plain"], found["batched"]
    np.testing.assert_allclose(batched, plain, rtol=0, atol=1e-12)
    assert batched_stats == plain_stats and not np.allclose(batched, z)
    monkeypatch.setenv("QCSANE_ATTACK_SEARCH", "fast")
    with pytest.raises(StudyError, match="QCSANE_ATTACK_SEARCH must be batched or plain"):
        perturb(method, z, 0.3, policy, critic, settings, np.random.default_rng(0))
