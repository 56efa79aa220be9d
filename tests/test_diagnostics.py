"""The held-out test return, the learning diagnostics of every epoch, and the learned entropy coefficient."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from qcsane import QCSANE, Config, Model
from qcsane import seeds as seeds_mod
from qcsane.buffer import ReplayBuffer, RunningNormalizer
from qcsane.envs import SpaceSpec
from qcsane.evaluation import epoch_test_episodes, heldout_test_episodes
from qcsane.files import read_csv
from qcsane.seeds import SeedStream
from qcsane.train import Trainer, diagnostics
from qcsane.train.diagnostics import Trajectories, complete_returns, discounted_returns


# ---------------------------------------------------------------------- held-out episodes
def test_heldout_seeds_are_disjoint_from_the_selection_seeds() -> None:
    for epoch in range(50):
        selection = {ep.seed for ep in epoch_test_episodes(3, 10, 7, epoch)}
        heldout = heldout_test_episodes(2, 10, 7, epoch)
        assert len({ep.seed for ep in heldout}) == 10 and not selection & {ep.seed for ep in heldout}
        assert all(ep.agent == 2 for ep in heldout)


def test_a_heldout_seed_equal_to_a_selection_seed_is_skipped(monkeypatch) -> None:
    real = seeds_mod.derive_seed

    def colliding(run_seed, stream, *keys):  # the held-out stream's first seed equals selection episode 1's
        if stream == SeedStream.HELDOUT_EPISODE and keys == (0, 0):
            return real(run_seed, SeedStream.TEST_EPISODE, 0, 1)
        return real(run_seed, stream, *keys)

    monkeypatch.setattr(seeds_mod, "derive_seed", colliding)
    selection = {ep.seed for ep in epoch_test_episodes(1, 3, 0, 0)}
    heldout = [ep.seed for ep in heldout_test_episodes(0, 3, 0, 0)]
    assert len(heldout) == 3 and not selection & set(heldout)


class ResetLog:
    """Records every reset seed of the test environments a Trainer made."""

    def __init__(self, trainer: Trainer) -> None:
        self.seeds: list[int | None] = []
        for env in trainer.test_envs:
            real = env.reset

            def reset(*a, _real=real, **kw):
                self.seeds.append(kw.get("seed"))
                return _real(*a, **kw)

            env.reset = reset  # type: ignore[method-assign]


@pytest.mark.slow
def test_a_run_logs_the_heldout_return_on_unseen_seeds_and_every_diagnostic(tiny_agent) -> None:
    agent = tiny_agent(epochs=2)
    trainer = Trainer(agent, agent.env_source, tensorboard=False)
    log = ResetLog(trainer)
    trainer.run()
    c = agent.config
    per_epoch = c.n_agents * c.num_test_episodes + c.num_test_episodes
    assert len(log.seeds) == 2 * per_epoch
    for epoch, row in enumerate(trainer.rows):
        seeds = log.seeds[epoch * per_epoch : (epoch + 1) * per_epoch]
        selection, heldout = seeds[: -c.num_test_episodes], seeds[-c.num_test_episodes :]
        assert heldout == [ep.seed for ep in heldout_test_episodes(row["selected_agent"], 2, c.seed, epoch)]
        assert not set(selection) & set(heldout)
        for key in ("eval_return_heldout", "alpha", *diagnostics.COLUMNS):
            assert math.isfinite(row[key]), key
        assert row["alpha"] == c.alpha


@pytest.mark.slow
def test_heldout_episodes_and_diagnostics_leave_training_unchanged(tiny_agent, monkeypatch) -> None:
    """They draw on no stream the training uses: with both stubbed out every other column is the same."""
    full = Trainer(tiny_agent(epochs=2, seed=3), tensorboard=False)
    full.run()
    monkeypatch.setattr(diagnostics, "epoch_diagnostics", lambda *a, **k: {})
    monkeypatch.setattr("qcsane.train.epoch.heldout_test_episodes", lambda agent, n, seed, epoch: [])
    with pytest.warns(RuntimeWarning):  # the mean of no held-out episode
        bare = Trainer(tiny_agent(epochs=2, seed=3), tensorboard=False)
        bare.run()
    for a, b in zip(full.rows, bare.rows):
        for key, value in b.items():
            if key not in ("time_s", "fps", "eval_return_heldout"):
                assert a[key] == value, key


# ---------------------------------------------------------------------- diagnostics of a hand-built model
def test_discounted_returns_and_the_truncated_tail() -> None:
    np.testing.assert_allclose(discounted_returns(np.array([1.0, 2.0, 4.0]), 0.5), [1 + 1 + 1, 2 + 2, 4])
    assert complete_returns(10, truncated=False, gamma=0.99) == 10
    assert complete_returns(1000, truncated=True, gamma=0.99) == 1000 - 459  # 0.99^459 < 0.01 < 0.99^458
    assert complete_returns(100, truncated=True, gamma=0.99) == 0


def hand_built(v: tuple[float, float] = (0.5, -2.0), biases: tuple[float, ...] = (0.0, 0.3, -0.4)) -> Model:
    """obs 2, act 2; both critics Q(s, a) = v . a exactly; agent i's deterministic action tanh(b_i) on both axes."""
    spec = SpaceSpec("hand", 2, 2, (-1.0, -1.0), (1.0, 1.0))
    cfg = Config(
        actor="mlp", activation="relu", n_agents=len(biases), hidden_sizes=(4, 4), batch_size=16, replay_size=64
    )
    model = Model(spec, cfg).to(torch.float64)
    w0 = torch.zeros(4, 4, dtype=torch.float64)
    w0[0, 2] = w0[1, 3] = 1.0  # hidden unit k = a_k + 10 > 0: relu passes it through
    b0 = torch.tensor([10.0, 10.0, 0.0, 0.0], dtype=torch.float64)
    w2 = torch.zeros(3, 4, dtype=torch.float64)
    w2[:, 0], w2[:, 1] = v
    b2 = torch.full((3,), -10.0 * sum(v), dtype=torch.float64)
    params = {"layer0.weight": w0, "layer0.bias": b0, "layer1.weight": torch.eye(4, dtype=torch.float64)}
    params.update({"layer1.bias": torch.zeros(4, dtype=torch.float64), "layer2.weight": w2, "layer2.bias": b2})
    for j in range(cfg.n_critics):
        model.critic.load_member_state(j, params)
    with torch.no_grad():
        for i, b in enumerate(biases):
            for name in ("trunk", "mu_head"):
                for p in getattr(model.actor, name).parameters():
                    p[i].zero_()
            model.actor.mu_head.bias[i].fill_(b)
    return model


def test_critic_bias_of_a_hand_built_critic() -> None:
    model = hand_built()
    traj = Trajectories()
    actions = [np.array([0.2, 0.1]), np.array([-0.4, 0.3]), np.array([1.0, 0.0])]
    for t, a in enumerate(actions):
        traj.observe(0, np.zeros(2), a, reward=1.0, term=t == 2, trunc=False)
    out = diagnostics.critic_bias(model, traj, gamma=0.5)
    q = [0.5 * a[0] - 2.0 * a[1] for a in actions]
    g = [1 + 0.5 + 0.25, 1 + 0.5, 1.0]
    assert out["critic_q"] == pytest.approx(np.mean(q)) and out["mc_return"] == pytest.approx(np.mean(g))
    assert out["critic_bias"] == pytest.approx(np.mean(q) - np.mean(g))
    # a truncated episode whose return misses its tail is left out
    traj.observe(1, np.zeros(2), np.array([0.9, 0.9]), reward=100.0, term=False, trunc=True)
    assert diagnostics.critic_bias(model, traj, gamma=0.5)["mc_return"] == pytest.approx(np.mean(g))


def test_action_gradient_and_diversity_of_hand_built_agents() -> None:
    model = hand_built(v=(0.5, -2.0), biases=(0.0, 0.3, -0.4))
    out = diagnostics.action_signal(model, np.random.default_rng(0).standard_normal((16, 2)))
    assert out["dq_da_norm"] == pytest.approx(math.hypot(0.5, 2.0))
    acts = np.tanh([0.0, 0.3, -0.4])
    pairs = [abs(acts[i] - acts[j]) * math.sqrt(2) for i in range(3) for j in range(i + 1, 3)]
    assert out["agent_diversity"] == pytest.approx(np.mean(pairs))
    assert math.isnan(diagnostics.action_signal(hand_built(biases=(0.1,)), np.zeros((4, 2)))["agent_diversity"])


def test_diagnostic_states_come_from_their_own_stream() -> None:
    buf = ReplayBuffer(2, 1, 100, RunningNormalizer(2))
    for k in range(100):
        buf.store(np.array([k, -k], dtype=np.float32), np.zeros(1), 0.0, np.zeros(2), False)
    a, b = diagnostics.diagnostic_states(buf, 0, 3), diagnostics.diagnostic_states(buf, 0, 3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, diagnostics.diagnostic_states(buf, 0, 4))


# ---------------------------------------------------------------------- learned alpha
def test_learned_alpha_is_off_by_default() -> None:
    assert Config().alpha_auto is False and Config.preset("qc-sane").alpha_auto is False
    model = Model(SpaceSpec("x", 3, 1, (-1.0,), (1.0,)), Config(hidden_sizes=(8, 8), batch_size=16, replay_size=64))
    assert model.log_alpha is None and model.alpha == 0.2


@pytest.mark.parametrize("target, direction", [(10.0, 1), (-50.0, -1)])
def test_learned_alpha_moves_toward_its_target(batch, cpu, target, direction) -> None:
    """alpha grows while the entropy is below the target, shrinks while it is above."""
    spec = SpaceSpec("x", 3, 2, (-1.0,) * 2, (1.0,) * 2)
    cfg = Config(
        hidden_sizes=(8, 8),
        batch_size=16,
        replay_size=64,
        alpha_auto=True,
        target_entropy_per_dim=target,
        alpha_lr=1e-2,
    )
    model = QCSANE(spec, cfg, cpu)
    alphas = [model.alpha]
    for step in range(20):
        model.update(batch(spec, 16, seed=step))
        alphas.append(model.alpha)
    assert all(direction * (b - a) > 0 for a, b in zip(alphas, alphas[1:]))
    assert alphas[0] == pytest.approx(0.2)


def test_learned_alpha_needs_a_positive_start() -> None:
    with pytest.raises(ValueError, match="alpha_auto"):
        Config(alpha_auto=True, alpha=0.0)


@pytest.mark.slow
def test_learned_alpha_is_saved_and_resumed(tmp_path, tiny_agent) -> None:
    agent = tiny_agent(epochs=1, alpha_auto=True)
    agent.learn(run_dir=tmp_path / "run", tensorboard=False)
    rows = read_csv(tmp_path / "run" / "metrics.csv")
    assert float(rows[-1]["alpha"]) == pytest.approx(agent.alpha) and agent.alpha != 0.2
    loaded = Model.load(tmp_path / "run" / "model_last.pt")
    assert loaded.alpha == pytest.approx(agent.alpha)
    assert loaded.alpha_opt is not None and loaded.alpha_opt.state_dict()["state"]
