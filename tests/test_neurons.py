"""Neuron models: the LIF's fused path is its plain autograd form, and a neuron defined here runs everywhere."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import torch

from qcsane import QCSANE, Config
from qcsane.errors import ConfigError, QcsaneError
from qcsane.neurons import NEURON_MODELS, NEURONS, Neuron, NeuronConstants, fire, register_neuron, zeros_like
from qcsane.nn.actors import SpikingActor


class PlainLIF(NeuronConstants):
    """The published LIF without its fused kernels: every pass on autograd."""

    fast = False


@dataclass(frozen=True)
class AdaptiveLIF(Neuron):
    """A LIF whose threshold rises by ``jump`` at each spike and relaxes back (an adaptive-threshold LIF)."""

    current_decay: float = 0.5
    voltage_decay: float = 0.75
    threshold: float = 0.5
    adaptation_decay: float = 0.8
    jump: float = 0.3

    name = "test-adaptive-lif"
    leak_ops_per_step = 3

    def initial(self, syn: Any) -> tuple[Any, ...]:
        zero = zeros_like(syn)
        return zero, zero, zero, zero

    def step(self, state: tuple[Any, ...], syn: Any) -> tuple[tuple[Any, ...], Any]:
        cur, volt, fired, adapt = state
        cur = cur * self.current_decay + syn
        volt = volt * self.voltage_decay * (1.0 - fired) + cur
        adapt = adapt * self.adaptation_decay + self.jump * fired
        fired = fire(volt, self.threshold + adapt, self.surrogate_window)
        return (cur, volt, fired, adapt), fired


@pytest.fixture
def adaptive():
    register_neuron(AdaptiveLIF.name, AdaptiveLIF)
    yield AdaptiveLIF.name
    NEURON_MODELS.pop(AdaptiveLIF.name, None)


def actor_pair(neuron: Neuron) -> tuple[SpikingActor, SpikingActor]:
    torch.manual_seed(0)
    fast = SpikingActor(3, 5, 2, hidden_sizes=(16, 12)).double()
    other = SpikingActor(3, 5, 2, hidden_sizes=(16, 12), neurons=neuron).double()
    other.load_state_dict(fast.state_dict())
    return fast, other


def outputs_and_gradients(actor: SpikingActor, obs: torch.Tensor) -> dict[str, torch.Tensor]:
    x = obs.clone().requires_grad_(True)
    eps = torch.randn(3, 9, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    action, logp = actor(x, eps=eps)
    assert logp is not None
    names, params = zip(*actor.named_parameters())
    grads = torch.autograd.grad((action.pow(2).sum() + logp.sum()), [x, *params])
    return {"action": action.detach(), "logp": logp.detach(), "obs": grads[0], **dict(zip(names, grads[1:]))}


def test_the_lifs_fused_path_is_its_plain_autograd_form() -> None:
    """Values and every gradient (parameters and observation) to float64 rounding."""
    fast, plain = actor_pair(PlainLIF())
    assert NEURONS.fast and not PlainLIF().fast
    obs = torch.randn(3, 9, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 2
    got, want = outputs_and_gradients(plain, obs), outputs_and_gradients(fast, obs)
    assert set(got) == set(want)
    for name in want:
        torch.testing.assert_close(got[name], want[name], rtol=1e-9, atol=1e-12, msg=name)
    assert want["obs"].abs().sum() > 0 and want["snn.0.weight"].abs().sum() > 0


def test_the_comparison_tells_another_neuron_apart() -> None:
    """The equality above can fail: an adaptive threshold changes the function."""
    fast, adaptive = actor_pair(AdaptiveLIF())
    obs = torch.randn(3, 9, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 2
    got, want = outputs_and_gradients(adaptive, obs), outputs_and_gradients(fast, obs)
    assert not torch.allclose(got["action"], want["action"])


def test_a_subclass_that_redefines_the_step_leaves_the_fused_path() -> None:
    class Leakier(NeuronConstants):
        def step(self, state, syn):
            return super().step(state, syn)

    assert NeuronConstants().fast and not Leakier().fast


def test_an_unknown_neuron_is_refused_naming_the_known_ones() -> None:
    with pytest.raises(ConfigError, match="unknown neuron model 'nope' .known: lif"):
        Config(neuron="nope")
    with pytest.raises(TypeError, match="must make a qcsane.neurons.Neuron"):
        register_neuron("bad", lambda: object())  # type: ignore[arg-type, return-value]


@pytest.mark.slow
def test_a_neuron_defined_in_a_test_trains_acts_is_attacked_counted_exported_and_refused_by_nir(
    tmp_path, tiny_agent, adaptive
) -> None:
    from qcsane.deploy.energy import energy_report, record_observations
    from qcsane.deploy.nir_export import export_nir
    from qcsane.deploy.onnx_export import export_onnx, verify_onnx

    agent = tiny_agent(neuron=adaptive, max_ep_len=60)
    assert isinstance(agent.actor, SpikingActor) and isinstance(agent.actor.neurons, AdaptiveLIF)
    agent.learn(300, run_dir=tmp_path / "run")
    assert agent.trainer is not None and agent.trainer.t == 300 and agent.updates and agent.updates > 0

    # acting: torch and the NumPy path compute the same neuron
    obs = np.random.default_rng(0).normal(size=(6, agent.spec.obs_dim))
    torch_actions = agent.act(obs, deterministic=True)
    numpy_actions = agent.actor.numpy_policy(agent.selected).act(obs.astype(np.float32))
    np.testing.assert_allclose(numpy_actions, torch_actions, atol=1e-5)
    action, _ = agent.predict(obs[0] * 0.1, deterministic=True)
    assert action.shape == (agent.spec.act_dim,) and np.all(np.isfinite(action))

    # the attacks' gradient with respect to the observation exists
    policy, _ = agent.differentiable()
    z = torch.as_tensor(obs, dtype=torch.float32).requires_grad_(True)
    (grad,) = torch.autograd.grad(policy(z).sum(), z)
    assert grad.abs().sum() > 0

    # saved and loaded where it is registered; a clear error where it is not
    path = agent.save(tmp_path / "adaptive.pt")
    again = QCSANE.load(path, device="cpu")
    np.testing.assert_allclose(again.act(obs, deterministic=True), torch_actions, atol=1e-6)

    energy = energy_report(agent, episodes=1)
    assert energy["totals"]["neuron_macs_per_action"] > 0

    raw, _ = record_observations(agent, agent.env_id, agent.selected, 1, 0, raw=True)
    result = verify_onnx(agent, export_onnx(agent, tmp_path / "policy.onnx"), raw)
    assert result["max_abs_action_error"] < 1e-5, result

    with pytest.raises(QcsaneError, match="neuron model 'test-adaptive-lif' has no NIR node.*export ONNX"):
        export_nir(agent, tmp_path / "policy.nir")
    assert not (tmp_path / "policy.nir").exists()

    NEURON_MODELS.pop(adaptive)
    with pytest.raises(QcsaneError, match="unknown neuron model 'test-adaptive-lif'.*register_neuron"):
        QCSANE.load(path, device="cpu")


IZHIKEVICH = '''
from dataclasses import dataclass

from qcsane.neurons import Neuron, fire, zeros_like


@dataclass(frozen=True)
class Izhikevich(Neuron):
    """Izhikevich (2003) in dimensionless units, forward Euler: v' = v^2 - u + I, u' = a (b v - u);
    after a spike (v > v_peak) v = c and u += d."""

    a: float = 0.1
    b: float = 0.25
    c: float = -0.5
    d: float = 0.1
    dt: float = 0.5
    v_peak: float = 1.0

    name = "izhikevich"
    leak_ops_per_step = 6

    def initial(self, syn):
        zero = zeros_like(syn)
        return zero, zero, zero

    def step(self, state, syn):
        v, u, fired = state
        v = v * (1.0 - fired) + self.c * fired
        u = u + self.d * fired
        v = v + self.dt * (v * v - u + syn)
        u = u + self.dt * self.a * (self.b * v - u)
        fired = fire(v, self.v_peak, self.surrogate_window)
        return (v, u, fired), fired
'''

TINY_FLAGS = (
    "--hidden-sizes 16 16 --epochs 1 --steps-per-epoch 150 --start-steps 100 --update-after 100 --update-every 25 "
    "--batch-size 32 --num-test-episodes 1 --max-ep-len 50 --backend stacked --no-progress --no-tensorboard"
).split()


@pytest.mark.slow
def test_a_neuron_named_by_its_import_path_trains_from_the_command_line_and_in_sweep_workers(tmp_path) -> None:
    """Issue 47: ``--neuron mypkg.neurons:Izhikevich`` reaches every process (the CLI's, forkserver sweep
    workers, a loader that never registered it); NIR export refuses it in one line naming it."""
    import json
    import os
    import subprocess
    import sys

    import yaml

    (tmp_path / "mypkg").mkdir()
    (tmp_path / "mypkg" / "__init__.py").write_text("")
    (tmp_path / "mypkg" / "neurons.py").write_text(IZHIKEVICH)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}
    qcsane = [sys.executable, "-m", "qcsane"]

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([*qcsane, *args], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)

    neuron = "mypkg.neurons:Izhikevich"
    trained = run("train", "--env", "InvertedPendulum-v5", "--neuron", neuron, "--out", "run", *TINY_FLAGS)
    assert trained.returncode == 0, trained.stderr
    assert json.loads((tmp_path / "run" / "config.json").read_text())["config"]["neuron"] == neuron
    probe = (
        "from qcsane import QCSANE\nagent = QCSANE.load('run/model_last.pt', device='cpu')\n"
        "print(type(agent.actor.neurons).__module__, type(agent.actor.neurons).__name__)"
    )
    loaded = subprocess.run([sys.executable, "-c", probe], env=env, cwd=tmp_path, capture_output=True, text=True)
    assert loaded.stdout.split() == ["mypkg.neurons", "Izhikevich"], loaded.stderr
    refused = run("export", "run", "--format", "nir", "--out", "policy.nir")
    assert refused.returncode != 0 and not (tmp_path / "policy.nir").exists()
    (error,) = [line for line in refused.stderr.splitlines() if "error" in line]  # one line, after the model's
    assert "the neuron model 'izhikevich' has no NIR node" in error and "export ONNX instead" in error

    spec = {
        "out": "sweep",
        "base": {
            "env": "Pendulum-v1",
            "neuron": neuron,
            "hidden_sizes": [16, 16],
            "epochs": 1,
            "steps_per_epoch": 100,
            "start_steps": 50,
            "update_after": 50,
            "update_every": 25,
            "batch_size": 32,
            "num_test_episodes": 1,
            "max_ep_len": 40,
        },
        "runtime": {"backend": "stacked"},
        "grid": {"variant": ["qc-sane"], "seed": [0]},
        "resources": {"cpus": 1, "gpus": 0},
    }
    (tmp_path / "sweep.yaml").write_text(yaml.safe_dump(spec))
    swept = run("sweep", "sweep.yaml", "--workers", "1")
    assert swept.returncode == 0, swept.stdout + swept.stderr
    (trial,) = (tmp_path / "sweep").glob("*/*/seed0")
    assert json.loads((trial / "config.json").read_text())["config"]["neuron"] == neuron

    wrong = run("train", "--env", "InvertedPendulum-v5", "--neuron", "mypkg.nowhere:X", "--out", "r2", *TINY_FLAGS)
    assert wrong.returncode == 2 and "cannot import 'mypkg.nowhere'" in wrong.stderr
