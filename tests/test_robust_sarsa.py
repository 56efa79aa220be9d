"""Robust Sarsa: n-step transitions by hand, Q^pi of a chain in closed form, the regulariser, the attack grid."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from qcsane.cli import main
from qcsane.errors import StudyError
from qcsane.studies.attacks.robust_sarsa import SarsaSettings, fit, transitions, worst_action_gap

GAMMA = 0.9


def inputs(length: int) -> np.ndarray:
    """One-hot of the step: a chain whose state is the time."""
    return np.eye(length)


def zero_policy(z: torch.Tensor) -> torch.Tensor:
    return torch.zeros(z.shape[0], 1, dtype=torch.float64)


def test_n_step_transitions_are_the_hand_computed_ones() -> None:
    rewards = np.array([1.0, 2.0, 3.0])
    done = transitions([(inputs(3), rewards, True)], GAMMA, n_step=2)
    assert done["return"].tolist() == pytest.approx([1 + 2 * GAMMA, 2 + 3 * GAMMA, 3.0])
    assert done["discount"].tolist() == pytest.approx([GAMMA**2, 0.0, 0.0])  # no bootstrap past the termination
    assert done["boot_z"][0].tolist() == inputs(3)[2].tolist() and done["start"].tolist() == [True, False, False]
    cut = transitions([(inputs(3), rewards, False)], GAMMA, n_step=2)  # truncated: the last step has no successor
    assert cut["return"].tolist() == pytest.approx([1 + 2 * GAMMA, 2.0])
    assert cut["discount"].tolist() == pytest.approx([GAMMA**2, GAMMA])
    assert [row.tolist() for row in cut["boot_z"]] == [inputs(3)[2].tolist()] * 2
    with pytest.raises(StudyError, match="at least one transition"):
        transitions([(inputs(1), np.array([1.0]), False)], GAMMA, n_step=2)


@pytest.mark.parametrize("iterations, close", [(300, True), (5, False)])
def test_the_fit_learns_a_chains_value_in_closed_form(iterations, close) -> None:
    """Reward 1 per step, termination after 12 steps: Q^pi(step t) = (1 - gamma^(12 - t)) / (1 - gamma).
    n_step 4 < 12, so the value of the early steps comes through the target network's bootstrap."""
    length = 12
    data = transitions([(inputs(length), np.ones(length), True)], GAMMA, n_step=4)
    settings = SarsaSettings(iterations=iterations, n_step=4, hidden=64, tau=0.05, lr=3e-3, reg=0.1)
    q, summary = fit(data, zero_policy, np.ones(1), settings, seed=0)
    with torch.no_grad():
        learned = q(data["z"], zero_policy(data["z"])).numpy()
    exact = (1 - GAMMA ** (length - np.arange(length))) / (1 - GAMMA)
    error = np.abs(learned - exact).max() / exact.max()
    assert (error < 1e-3) == close, (error, learned, exact)
    assert summary["transitions"] == length


def test_the_regulariser_flattens_q_around_the_policys_actions() -> None:
    """The data never vary the action, so nothing but the regulariser constrains dQ/da at the data."""
    length = 12
    data = transitions([(inputs(length), np.ones(length), True)], GAMMA, n_step=4)
    gap = {}
    for reg in (0.0, 10.0):
        settings = SarsaSettings(iterations=300, n_step=4, hidden=64, tau=0.05, lr=3e-3, reg=reg, action_eps=0.2)
        q, _ = fit(data, zero_policy, np.ones(1), settings, seed=0)
        gen = torch.Generator().manual_seed(1)
        gap[reg] = float(worst_action_gap(q, data["z"], zero_policy(data["z"]), torch.tensor([0.2]), 5, gen))
    assert gap[10.0] < 0.1 * gap[0.0], gap


def test_bad_sarsa_settings_are_refused() -> None:
    with pytest.raises(StudyError, match="sarsa_eps and sarsa_reg must be at least 0"):
        SarsaSettings.from_params({"sarsa_reg": -1})
    with pytest.raises(StudyError, match="sarsa_episodes, sarsa_iterations"):
        SarsaSettings.from_params({"sarsa_episodes": 0})
    assert SarsaSettings.from_params({"sarsa_eps": 0.05, "eps": [0.1]}) == SarsaSettings(action_eps=0.05)


@pytest.mark.slow
def test_the_sarsa_attack_on_a_model_and_its_reuse(tmp_path, capsys, tiny_agent) -> None:
    agent = tiny_agent("qc-sane", max_ep_len=30)
    agent.save(tmp_path / "m.pt")
    base = ["attack", str(tmp_path / "m.pt"), "--episodes", "2", "--steps", "2", "--samples", "2", "--json"]
    base.append("--allow-untrained")  # an untrained tiny model: the subject is robust Sarsa
    small = ["--sarsa-episodes", "2", "--sarsa-iterations", "20"]
    assert main([*base, *small, "--method", "sarsa", "rs", "--objective", "sarsa", "--eps", "0", "0.05"]) == 0
    first = json.loads(capsys.readouterr().out)
    cells = {c["method"]: c for c in first["cells"]}
    assert set(cells) == {"clean", "sarsa", "rs"} and cells["rs"]["objective"] == "sarsa"
    assert 0 < cells["sarsa"]["max_abs_perturbation"] <= 0.05 + 1e-6
    fitted = cells["sarsa"]["sarsa"]
    assert fitted["settings"]["iterations"] == 20 and fitted["transitions"] > 0 and cells["rs"]["sarsa"] == fitted
    assert main([*base, *small, "--method", "sarsa", "rs", "--objective", "sarsa", "--eps", "0.05"]) == 0
    assert json.loads(capsys.readouterr().out)["cells"] == first["cells"]  # same settings: kept
    assert main([*base, "--sarsa-episodes", "2", "--sarsa-iterations", "30", "--method", "sarsa", "--eps", "0.05"]) == 0
    again = {c["method"]: c for c in json.loads(capsys.readouterr().out)["cells"]}
    assert again["sarsa"]["sarsa"]["settings"]["iterations"] == 30  # other settings: refitted, recomputed
    assert again["clean"] == cells["clean"]
    # a scan: one cell per (eps, reg) pair, each with its own fit and convergence check
    scan = ["--sarsa-eps", "0.02", "0.05", "--sarsa-reg", "0.1"]
    assert main([*base, *small, *scan, "--method", "sarsa", "mad", "--eps", "0.05"]) == 0
    scanned = {c["method"]: c for c in json.loads(capsys.readouterr().out)["cells"]}
    assert set(scanned) == {"clean", "sarsa:0.02:0.1", "sarsa:0.05:0.1", "mad"}
    fits = [scanned[m]["sarsa"] for m in ("sarsa:0.02:0.1", "sarsa:0.05:0.1")]
    assert [f["settings"]["action_eps"] for f in fits] == [0.02, 0.05]
    assert all(isinstance(f["converged"], bool) and f["td_drift"] >= 0 and f["value_error"] >= 0 for f in fits)
    assert main([*base, "--method", "sarsa", "--eps", "0.05", "--sarsa-reg", "-1"]) == 2
    assert "sarsa_eps and sarsa_reg must be at least 0" in capsys.readouterr().err
