"""The spiking actor's populations as an operation count sees them: sizes, fan-outs, events per unit of rate.

One definition serves the count of ``qcsane energy`` (:mod:`qcsane.deploy.energy`, from recorded spikes)
and the firing penalty that trains for it (:func:`qcsane.losses.firing_penalty`, from the update's
differentiable rates). Populations, input to output: the encoder's regular-spike neurons, every hidden
LIF layer, the output population. A spike costs one synaptic event (SOP) per outgoing synapse; the
output population's one synapse per neuron is its decoder weight.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any


def population_names(n_hidden: int) -> list[str]:
    """encoder, hidden0, ..., output."""
    return ["encoder", *(f"hidden{i}" for i in range(n_hidden)), "output"]


def population_sizes(obs_dim: int, act_dim: int, config: Any) -> list[int]:
    """Neurons per population: obs_dim x encoder_pop_dim, the hidden sizes, act_dim x decoder_pop_dim."""
    return [obs_dim * config.encoder_pop_dim, *config.hidden_sizes, act_dim * config.decoder_pop_dim]


def fan_outs(act_dim: int, config: Any) -> list[int]:
    """Outgoing synapses per neuron of each population: each feeds the next; the output feeds the decoder."""
    return [*config.hidden_sizes, act_dim * config.decoder_pop_dim, 1]


def mlp_macs(obs_dim: int, hidden_sizes: Sequence[int], act_dim: int) -> float:
    """MACs of one action of the same-size MLP actor's mean path (one per weight)."""
    sizes = [obs_dim, *hidden_sizes, act_dim]
    return float(sum(a * b for a, b in zip(sizes[:-1], sizes[1:])))


def sops_per_mac(obs_dim: int, act_dim: int, config: Any) -> list[float]:
    """Per population, the synaptic events per action at firing rate 1, over the same-size MLP's MACs per action.

    With rates r_p (spikes per neuron per time step), sum_p r_p w_p is the actor's SOPs per action
    as a multiple of the MLP's MACs: spike_ts x neurons x fan-out x rate, summed, over the MACs.
    """
    macs = mlp_macs(obs_dim, config.hidden_sizes, act_dim)
    sizes, outs = population_sizes(obs_dim, act_dim, config), fan_outs(act_dim, config)
    return [config.spike_ts * n * f / macs for n, f in zip(sizes, outs)]
