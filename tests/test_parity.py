"""Parity with the published spiking actor: the stacked actor and the reference, on every golden file.

The files ship in tests/data/golden; $QCSANE_GOLDEN_DIR adds further directories (separated by
the path separator) of the same format.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from helpers import encoder_spikes, member_grad

from qcsane.nn.actors import SpikingActor
from qcsane.reference import PopSANAgent

DIRS = [Path(__file__).parent / "data" / "golden"] + [
    Path(d) for d in os.environ.get("QCSANE_GOLDEN_DIR", "").split(os.pathsep) if d
]
FILES = sorted(f for d in DIRS for f in d.glob("*.npz"))
OUTPUTS = ("encoder_spikes", "output_rates", "mu", "log_std", "logp", "action", "deterministic_action")
RTOL = 1e-9


def test_golden_files_present() -> None:
    assert len([f for f in FILES if f.parent == DIRS[0]]) >= 2, f"reference files missing from {DIRS[0]}"


def assert_close(name: str, got: np.ndarray, ref: np.ndarray) -> None:
    assert got.shape == ref.shape, f"{name}: shape {got.shape}, reference {ref.shape}"
    scale = max(float(np.abs(ref).max()), 1e-300)
    err = float(np.abs(got - ref).max()) / scale
    assert err <= RTOL, f"{name}: relative error {err:.3e} > {RTOL:g}"


def load_case(path: Path):
    data = np.load(path, allow_pickle=False)
    scalar = lambda key: data[key].item()  # noqa: E731
    hp = SimpleNamespace(
        obs_dim=int(scalar("obs_dim")),
        act_dim=int(scalar("act_dim")),
        act_limit=float(scalar("act_limit")),
        encoder_pop_dim=int(scalar("encoder_pop_dim")),
        decoder_pop_dim=int(scalar("decoder_pop_dim")),
        hidden_sizes=tuple(int(h) for h in np.atleast_1d(data["hidden_sizes"])),
        spike_ts=int(scalar("spike_ts")),
        mean_range=tuple(float(x) for x in data["mean_range"]),
        encoder_std=float(scalar("encoder_std")),
        activation=str(scalar("log_std_activation")),
    )
    params = {k[len("param/") :]: torch.from_numpy(data[k]) for k in data.files if k.startswith("param/")}
    return data, hp, params


def check_outputs_and_gradients(path, data, got: dict[str, torch.Tensor], members: int, grad_of) -> None:
    """``got`` [members, ...] against the file; then the gradients of the file's scalar loss."""
    for m in range(members):
        for name in OUTPUTS:
            assert_close(f"{path.name} member {m} {name}", got[name][m].detach().numpy(), data[name])
    g = lambda key: torch.from_numpy(data[key]).expand(members, *data[key].shape)  # noqa: E731
    loss = (
        (got["mu"] * g("grad_out_mu")).sum()
        + (got["log_std"] * g("grad_out_log_std")).sum()
        + (got["logp"] * g("grad_out_logp")).sum()
        + (got["action"] * g("grad_out_action")).sum()
    )
    assert_close(f"{path.name} loss", loss.detach().numpy() / members, data["loss"])
    loss.backward()
    for key in data.files:
        if key.startswith("grad/"):
            for m in range(members):
                assert_close(f"{path.name} member {m} {key}", grad_of(m, key[len("grad/") :]).numpy(), data[key])


def run_stacked(path: Path, members: int) -> None:
    data, hp, params = load_case(path)
    kw = {k: v for k, v in vars(hp).items() if k not in ("obs_dim", "act_dim")}
    actor = SpikingActor(members, hp.obs_dim, hp.act_dim, **kw).double()
    expected = set(actor.layout())
    assert set(params) == expected, f"{path.name}: names differ: {sorted(set(params) ^ expected)}"
    for m in range(members):
        actor.load_member_state(m, params)
    obs, eps = torch.from_numpy(data["obs"]), torch.from_numpy(data["eps"])
    obs_n, eps_n = obs.expand(members, *obs.shape), eps.expand(members, *eps.shape)
    mu, log_std = actor.mean_and_log_std(obs_n)
    action, logp = actor(obs_n, eps=eps_n)
    got = {
        "encoder_spikes": encoder_spikes(actor, obs_n).permute(0, 2, 3, 1),  # [n, T, B, N] -> published [B, N, T]
        "output_rates": actor.output_rates(obs_n),
        "mu": mu,
        "log_std": torch.clamp(log_std, -20.0, 2.0),
        "logp": logp,
        "action": action,
        "deterministic_action": actor(obs_n, deterministic=True, with_logprob=False)[0],
    }
    check_outputs_and_gradients(path, data, got, members, lambda m, name: member_grad(actor, m, name))


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_stacked_actor_matches_the_published_actor(path: Path) -> None:
    run_stacked(path, members=1)


@pytest.mark.parametrize("path", FILES[:1], ids=[p.stem for p in FILES[:1]])
def test_parity_in_a_stacked_ensemble(path: Path) -> None:
    """Each member of a stacked ensemble computes exactly the published single actor."""
    run_stacked(path, members=3)


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_reference_agent_matches_the_published_actor(path: Path) -> None:
    data, hp, params = load_case(path)
    agent = PopSANAgent(hp.obs_dim, hp.act_dim, hp, hp.act_limit).double()
    agent.load_state_dict(params)  # the published names are the reference's own
    obs, eps = torch.from_numpy(data["obs"]), torch.from_numpy(data["eps"])
    mu, log_std = agent.mean_and_log_std(obs)
    action, logp = agent(obs, eps)
    got = {
        "encoder_spikes": torch.stack(agent.encode(obs), -1),
        "output_rates": agent.output_rates(obs),
        "mu": mu,
        "log_std": torch.clamp(log_std, -20.0, 2.0),
        "logp": logp,
        "action": action,
        "deterministic_action": agent(obs, None)[0],
    }
    grads = dict(agent.named_parameters())
    check_outputs_and_gradients(path, data, {k: v[None] for k, v in got.items()}, 1, lambda m, k: grads[k].grad)
