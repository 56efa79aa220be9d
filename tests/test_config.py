"""Config: Table I defaults, presets, docs for every field, clear errors."""

from __future__ import annotations

import math

import pytest

from qcsane.config import PRESETS, Config, ConfigError, field_docs
from qcsane.runtime import Runtime


def test_table_one_defaults() -> None:
    c = Config()
    assert (c.epochs, c.spike_ts, c.tau, c.start_steps, c.update_every) == (100, 5, 0.005, 10_000, 50)
    assert (c.gamma, c.alpha, c.replay_size, c.steps_per_epoch, c.update_after) == (0.99, 0.2, 10**6, 10_000, 1000)
    assert (c.actor_lr, c.log_std_lr, c.critic_lr, c.batch_size) == (1e-4, 3e-4, 3e-4, 256)
    assert c.mean_range == (-3.0, 3.0) and math.isclose(c.encoder_std, math.sqrt(0.15))
    assert c.hidden_sizes == (256, 256) and c.quantiles == (0.1, 0.5, 0.9)
    assert (c.n_agents, c.n_critics, c.num_test_episodes, c.encoder_pop_dim, c.decoder_pop_dim) == (3, 2, 10, 10, 10)
    assert (c.activation, c.critic_loss, c.actor) == ("selu", "quantile", "spiking")


def test_every_field_has_a_docstring() -> None:
    docs = field_docs()
    missing = [f for f in Config.__dataclass_fields__ if not docs.get(f)]
    assert not missing, missing


def test_presets() -> None:
    fig4 = {"qc-sane", "popsan", "popsan-selu", "popsan-quantile", "popsan-ensemble", "sac"}
    tqc = {"popsan-tqc", "popsan-tqc-nodrop", "qc-sane-tqc"}
    assert set(PRESETS) == fig4 | {"qc-sane-per-head", "qc-sane-alpha", "qc-sane-mse"} | tqc
    assert Config.preset("qc-sane-tqc") == Config(critic_loss="tqc", drop_per_net=2)
    assert Config.preset("popsan-tqc-nodrop") == Config.preset("popsan", critic_loss="tqc", drop_per_net=0)
    assert Config.preset("popsan-tqc").tqc_quantiles == 25  # sb3-contrib's TQC defaults: 25 atoms, 2 dropped
    assert Config.preset("qc-sane-per-head") == Config(critic_loss="quantile_per_head")
    assert Config.preset("qc-sane-alpha") == Config(alpha_auto=True)
    assert Config.preset("qc-sane-mse") == Config(critic_loss="mse")
    p = Config.preset("popsan")
    assert (p.n_agents, p.critic_loss, p.activation, p.actor) == (1, "mse", "relu", "spiking")
    s = Config.preset("sac", seed=4)
    assert (s.actor, s.critic_loss, s.seed) == ("mlp", "mse", 4)
    assert Config.preset("qc-sane") == Config()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(quantiles=(0.1, 1.0)), "quantiles"),
        (dict(quantiles=()), "quantiles"),
        (dict(n_agents=0), "n_agents"),
        (dict(critic_loss="huber"), "critic_loss must be one of quantile, quantile_per_head, tqc, mse"),
        (dict(hidden_sizes=(64, -1)), "hidden_sizes"),
        (dict(batch_size=-5), "batch_size"),
        (dict(activation="tanh"), "activation"),
        (dict(gamma=1.5), "gamma"),
        (dict(mean_range=(3, -3)), "mean_range"),
        (dict(critic_loss="tqc", tqc_quantiles=2, drop_per_net=2), "drop_per_net"),
    ],
)
def test_invalid_values_raise_naming_the_field(kwargs, match) -> None:
    with pytest.raises(ConfigError, match=match):
        Config(**kwargs)


def test_unknown_preset_and_field() -> None:
    with pytest.raises(ConfigError, match="preset must be one of"):
        Config.preset("td3")
    with pytest.raises(ConfigError, match="unknown config field"):
        Config.from_dict({"learning_rate": 1.0})


def test_json_round_trip() -> None:
    c = Config.preset("popsan-quantile", quantiles=(0.1, 0.9, 0.2, 0.8))
    assert Config.from_dict(c.to_dict()) == c


def test_runtime_is_validated_and_not_part_of_the_config() -> None:
    assert Runtime().backend == "compiled-update" and Runtime().precision == "fp32"
    for kwargs, match in [
        (dict(device="tpu"), "device"),
        (dict(backend="jit"), "backend"),
        (dict(threads=0), "threads"),
    ]:
        with pytest.raises(ConfigError, match=match):
            Runtime(**kwargs)
    assert "device" not in Config().to_dict() and "compile" not in Config().to_dict()
