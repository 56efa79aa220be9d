"""Spike statistics of a trained spiking actor on real episodes, operation counts and an energy estimate.

On neuromorphic hardware a spike costs one accumulate per outgoing synapse (a synaptic
operation, SOP) and a silent neuron costs nothing; a dense network costs one
multiply-accumulate (MAC) per weight per evaluation. Per population of the spiking actor
(the encoder's regular-spike neurons, every hidden LIF layer, the output population) this
counts, per action (one action = ``spike_ts`` time steps):

* ``firing_rate``: spikes per neuron per time step;
* ``sops_per_action``: spikes times fan-out (the output population's fan-out is the
  decoder's one weight per neuron);
* ``dense_macs_per_step``: the MACs of the same synapses evaluated densely once (fan-in
  times fan-out).

The totals compare the spiking actor with two dense baselines, with and without the
neurons' own per-step work (four ratios; :func:`totals`):

* **this network run densely**: ``spike_ts`` x the dense MACs per step (what ``predict``
  and the ONNX graph execute);
* **the same-size MLP actor** (SAC's: obs -> hidden sizes -> action, one MAC per weight),
  the ANN a user would deploy instead;
* **neuron updates**: per step, every LIF neuron's two leaky multiply-adds (current, voltage)
  and its bias addition, and every encoder neuron's accumulation; they run on the spiking
  side and on the densely run network alike, not in the MLP.

The headline (``ratio``) is the fairest: against the same-size MLP, neuron updates counted.
The Gaussian receptive fields that feed the encoder are not spiking: ``host_macs_per_action``
(one MAC per receptive field) on the spiking network's sides. The log-std network is not
evaluated for deterministic actions and is not counted. Defaults 0.9 pJ per accumulate and
4.6 pJ per multiply-accumulate (32-bit float, 45 nm, Horowitz 2014). The ratios are arithmetic
only (no memory access, routing or static power); ``ratios_with_memory`` add one weight read
(``e_read``, 5 pJ: a 32-bit word from an 8 KB SRAM, Horowitz 2014) per synaptic event and per
MAC, which is what erases the advantage of a spiking net that makes more synaptic events than
the MLP makes MACs. ``headline`` says both, with the counts, in one sentence.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np

from qcsane.deploy.constants import DEFAULT_ENERGY, EnergyConstants
from qcsane.envs import EnvLike, EnvSource, env_source
from qcsane.errors import StudyError
from qcsane.model import Model
from qcsane.neurons import neuron_model
from qcsane.seeds import SeedStream, derive_seed
from qcsane.synapses import fan_outs, mlp_macs, population_names


def count_operations(trains: list[np.ndarray], fan_outs: list[int]) -> list[dict[str, Any]]:
    """Per population: neurons, firing rate, SOPs and dense MACs per action, from spikes [N, T, B]."""
    names = population_names(len(trains) - 2)
    rows = []
    for name, spikes, fan_out in zip(names, trains, fan_outs):
        neurons, T, B = spikes.shape
        per_action = float(spikes.sum()) / B
        rows.append(
            {
                "name": name,
                "neurons": int(neurons),
                "firing_rate": per_action / (neurons * T),
                "spikes_per_action": per_action,
                "sops_per_action": per_action * fan_out,
                "dense_macs_per_step": float(neurons * fan_out),
            }
        )
    return rows


def totals(
    layers: list[dict[str, Any]],
    host_macs: float,
    mlp: float,
    spike_ts: int,
    constants: EnergyConstants,
    leak_ops_per_step: int = 2,
) -> dict[str, Any]:
    """Operations and energy per action of the spiking actor and of both dense baselines; the four ratios.

    ``leak_ops_per_step``: the multiplications each spiking neuron makes per step (the LIF's two leaks).
    """
    e_ac, e_mac = constants.e_ac, constants.e_mac
    sops = sum(r["sops_per_action"] for r in layers)
    dense_step = sum(r["dense_macs_per_step"] for r in layers)
    encoder, lif = layers[0]["neurons"], sum(r["neurons"] for r in layers[1:])
    neuron_macs = float(leak_ops_per_step * lif * spike_ts)  # e.g. the LIF's current and voltage leaks, every step
    neuron_acs = float((lif + encoder) * spike_ts)  # LIF bias additions, encoder accumulations
    neurons_pj = neuron_macs * e_mac + neuron_acs * e_ac
    spiking = sops * e_ac + host_macs * e_mac
    snn_dense = (spike_ts * dense_step + host_macs) * e_mac
    mlp_pj = mlp * e_mac
    out: dict[str, Any] = {
        "sops_per_action": sops,
        "host_macs_per_action": host_macs,
        "neuron_macs_per_action": neuron_macs,
        "neuron_acs_per_action": neuron_acs,
        "dense_macs_per_step": dense_step,
        "snn_dense_macs_per_action": spike_ts * dense_step,
        "mlp_macs_per_action": mlp,
        "energy_spiking_pj": spiking,
        "energy_spiking_with_neurons_pj": spiking + neurons_pj,
        "energy_snn_dense_pj": snn_dense,
        "energy_snn_dense_with_neurons_pj": snn_dense + neurons_pj,
        "energy_mlp_pj": mlp_pj,
        "ratios": {
            "snn_dense": snn_dense / spiking,
            "snn_dense_with_neurons": (snn_dense + neurons_pj) / (spiking + neurons_pj),
            "mlp": mlp_pj / spiking,
            "mlp_with_neurons": mlp_pj / (spiking + neurons_pj),
        },
        "ratio": mlp_pj / (spiking + neurons_pj),
        "ratio_is": "same-size MLP actor's energy / the spiking actor's, neuron updates counted",
    }
    reads = constants.e_read
    spiking_mem = sops * (e_ac + reads) + host_macs * (e_mac + reads) + neurons_pj
    mlp_mem = mlp * (e_mac + reads)
    out["energy_spiking_with_memory_pj"], out["energy_mlp_with_memory_pj"] = spiking_mem, mlp_mem
    out["ratios_with_memory"] = {"mlp_with_neurons": mlp_mem / spiking_mem}
    out["headline"] = (
        f"{sops:.0f} synaptic events per action against the same-size MLP's {mlp:.0f} MACs "
        f"({sops / mlp:.2f}x as many operations); energy ratio MLP / spiking {out['ratio']:.2f}x counting "
        f"arithmetic only ({e_ac:g} pJ per accumulate, {e_mac:g} pJ per MAC, neuron updates included), "
        f"{mlp_mem / spiking_mem:.2f}x with one {reads:g} pJ weight read per synaptic event and per MAC"
    )
    return out


def record_observations(
    model: Model, env: EnvLike | EnvSource, agent: int, episodes: int, seed: int, raw: bool = False
) -> tuple[np.ndarray, list[float]]:
    """Observations the agent sees on deterministic episodes (normalised, or ``raw``) and each episode's return."""
    source = env_source(env)
    test_env = source.test_env(model.config.max_ep_len)
    policy = model.actor.numpy_policy(agent)
    seen, returns = [], []
    try:
        for j in range(episodes):
            obs, _ = test_env.reset(seed=derive_seed(seed, SeedStream.EVALUATE, j))
            total, done = 0.0, False
            while not done:
                z = model.normalizer.normalize(np.asarray(obs)[None])
                seen.append(np.asarray(obs, dtype=np.float64) if raw else z[0])
                action = policy.act(z.astype(np.float32))[0]
                obs, reward, terminated, truncated, _ = test_env.step(action)
                total, done = total + float(reward), bool(terminated or truncated)
            returns.append(total)
    finally:
        test_env.close()
    return np.asarray(seen, dtype=np.float64 if raw else np.float32), returns


def energy_report(
    model: Model,
    env: EnvLike | EnvSource | None = None,
    agents: list[int] | None = None,
    episodes: int = 5,
    seed: int = 0,
    constants: EnergyConstants = DEFAULT_ENERGY,
) -> dict[str, Any]:
    """Spike statistics, operation counts and energy per action of each agent on real episodes."""
    if model.config.actor != "spiking":
        raise StudyError("energy statistics need a spiking actor (this model's actor is an MLP)")
    if episodes < 1:
        raise StudyError("episodes must be at least 1")
    agents = [model.selected] if agents is None else agents
    c, s = model.config, model.spec
    outs = fan_outs(s.act_dim, c)
    host_macs = float(s.obs_dim * c.encoder_pop_dim)
    per_agent = []
    for agent in agents:
        obs, returns = record_observations(model, env if env is not None else model.env_id, agent, episodes, seed)
        trains = model.actor.numpy_policy(agent).spike_trains(obs)
        layers = count_operations(trains, outs)
        mlp = mlp_macs(s.obs_dim, c.hidden_sizes, s.act_dim)
        leaks = neuron_model(c.neuron).leak_ops_per_step
        per_agent.append(
            {
                "agent": agent,
                "layers": layers,
                "totals": totals(layers, host_macs, mlp, c.spike_ts, constants, leaks),
                "episodes": {"count": episodes, "returns": returns, "actions": int(obs.shape[0])},
            }
        )
    # the headline is the acting agent's, when it was counted
    first = next((entry for entry in per_agent if entry["agent"] == model.selected), per_agent[0])
    return {
        "env_id": model.env_id,
        # which snapshot was measured: a study's off baseline is an earlier snapshot of a longer run
        "steps_trained": model.steps_trained,
        "updates": model.updates,
        "selected": model.selected,
        "agent": first["agent"],
        "spike_ts": c.spike_ts,
        "layers": first["layers"],
        "totals": first["totals"],
        "episodes": first["episodes"],
        "agents": per_agent,
        "constants": asdict(constants),
    }
