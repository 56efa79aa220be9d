"""Parity with the published spiking actor: every reference file in QCSANE_GOLDEN_DIR."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from qcsane.networks import SpikingActor

GOLDEN_DIR = Path(os.environ.get("QCSANE_GOLDEN_DIR", Path(__file__).resolve().parents[2] / "shared" / "golden"))
FILES = sorted(GOLDEN_DIR.glob("*.npz"))
OUTPUTS = ("encoder_spikes", "output_rates", "mu", "log_std", "logp", "action", "deterministic_action")
RTOL = 1e-9


def test_golden_files_present() -> None:
    assert FILES, f"no *.npz reference files in {GOLDEN_DIR} (set QCSANE_GOLDEN_DIR)"


def assert_close(name: str, got: np.ndarray, ref: np.ndarray) -> None:
    assert got.shape == ref.shape, f"{name}: shape {got.shape}, reference {ref.shape}"
    scale = max(float(np.abs(ref).max()), 1e-300)
    err = float(np.abs(got - ref).max()) / scale
    assert err <= RTOL, f"{name}: relative error {err:.3e} > {RTOL:g}"


def run_case(path: Path, layerwise: bool, members: int) -> None:
    data = np.load(path, allow_pickle=False)
    scalar = lambda key: data[key].item()  # noqa: E731
    obs_dim, act_dim = int(scalar("obs_dim")), int(scalar("act_dim"))
    actor = SpikingActor(
        members=members,
        obs_dim=obs_dim,
        act_dim=act_dim,
        act_limit=float(scalar("act_limit")),
        encoder_pop_dim=int(scalar("encoder_pop_dim")),
        decoder_pop_dim=int(scalar("decoder_pop_dim")),
        hidden_sizes=[int(h) for h in np.atleast_1d(data["hidden_sizes"])],
        spike_ts=int(scalar("spike_ts")),
        mean_range=tuple(float(x) for x in data["mean_range"]),
        encoder_std=float(scalar("encoder_std")),
        activation=str(scalar("log_std_activation")),
        layerwise=layerwise,
    ).double()
    params = {k[len("param/") :]: torch.from_numpy(data[k]) for k in data.files if k.startswith("param/")}
    expected = set(actor.published_names())
    assert set(params) == expected, (
        f"{path.name}: parameter names differ: extra {sorted(set(params) - expected)}, "
        f"missing {sorted(expected - set(params))}"
    )
    for m in range(members):
        actor.load_published(m, params)

    obs = torch.from_numpy(data["obs"])
    eps = torch.from_numpy(data["eps"])
    assert obs.shape[1] == obs_dim and eps.shape == (obs.shape[0], act_dim), f"{path.name}: bad obs/eps shapes"
    obs_n, eps_n = obs.expand(members, *obs.shape), eps.expand(members, *eps.shape)
    spikes = actor.encoder_spikes(obs_n)  # [n, T, B, N] -> published [B, N, T]
    rates = actor.output_rates(obs_n)
    mu, log_std = actor.mean_and_log_std(obs_n)
    action, logp = actor(obs_n, eps=eps_n)
    det, _ = actor(obs_n, deterministic=True, with_logprob=False)
    clamped = torch.clamp(log_std, -20.0, 2.0)
    got = {
        "encoder_spikes": spikes.permute(0, 2, 3, 1),
        "output_rates": rates,
        "mu": mu,
        "log_std": clamped,
        "logp": logp,
        "action": action,
        "deterministic_action": det,
    }
    for m in range(members):
        for name in OUTPUTS:
            assert_close(f"{path.name} member {m} {name}", got[name][m].detach().numpy(), data[name])

    g = lambda key: torch.from_numpy(data[key]).expand(members, *data[key].shape)  # noqa: E731
    loss = (
        (mu * g("grad_out_mu")).sum()
        + (clamped * g("grad_out_log_std")).sum()
        + (logp * g("grad_out_logp")).sum()
        + (action * g("grad_out_action")).sum()
    )
    assert_close(f"{path.name} loss", loss.detach().numpy() / members, data["loss"])
    actor.zero_grad()
    loss.backward()
    for name in expected:
        ref = data[f"grad/{name}"]
        for m in range(members):
            assert_close(f"{path.name} member {m} grad/{name}", actor.published_grad(m, name).numpy(), ref)


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
@pytest.mark.parametrize("layerwise", [True, False], ids=["layerwise", "stepwise"])
def test_parity(path: Path, layerwise: bool) -> None:
    run_case(path, layerwise, members=1)


@pytest.mark.parametrize("path", FILES[:1], ids=[p.stem for p in FILES[:1]])
def test_parity_in_a_stacked_ensemble(path: Path) -> None:
    """Each member of a stacked ensemble computes exactly the published single actor."""
    run_case(path, layerwise=True, members=3)
