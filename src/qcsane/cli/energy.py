"""``qcsane energy``: spike statistics, SOPs vs MACs and the energy per action of a trained spiking actor."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from qcsane.cli.common import CLIError, add_untrained_flag, check_trained
from qcsane.deploy.constants import EnergyConstants

ENERGY = EnergyConstants()


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "energy",
        help="spike statistics, synaptic operations vs dense MACs, and the estimated energy per action",
        description="Runs the agent deterministically on real episodes of its environment and reports, per "
        "population of the spiking network, the firing rate, synaptic operations (SOPs) per action and the "
        "multiply-accumulates of the equivalent dense network, then an energy estimate (constants printed).",
    )
    p.add_argument("target", help="run directory (its model_best.pt) or model file")
    p.add_argument("--episodes", type=int, default=5, help="deterministic episodes per agent (default 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes' resets (default 0)")
    p.add_argument("--agent", choices=["selected", "all"], default="selected", help="which agents (default selected)")
    p.add_argument(
        "--e-ac", type=float, default=ENERGY.e_ac, help="pJ per accumulate (default %(default)s: 32-bit float, 45 nm)"
    )
    p.add_argument("--e-mac", type=float, default=ENERGY.e_mac, help="pJ per multiply-accumulate (default %(default)s)")
    p.add_argument(
        "--e-read", type=float, default=ENERGY.e_read, help="pJ per weight read, the memory term (default %(default)s)"
    )
    p.add_argument("--out", help="folder for energy.json and energy_firing_rates.png (default: next to the model)")
    p.add_argument("--raster", help="also draw a spike raster of the first 40 actions to this .png")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    add_untrained_flag(p)
    p.set_defaults(func=cmd_energy)


def cmd_energy(args: argparse.Namespace) -> int:
    from qcsane.deploy.energy import energy_report, record_observations
    from qcsane.files import atomic_write_json
    from qcsane.model import Model
    from qcsane.rundir.zoo import resolve_model
    from qcsane.studies.figures.plots import firing_rate_bars, spike_raster
    from qcsane.synapses import population_names

    if args.e_ac <= 0 or args.e_mac <= 0 or args.e_read < 0:
        raise CLIError("--e-ac and --e-mac must be positive, --e-read at least 0")
    model_path, folder = resolve_model(args.target)
    model = Model.load(model_path, device="cpu")
    check_trained(model, model_path, args.allow_untrained)
    agents = list(range(model.config.n_agents)) if args.agent == "all" else [model.selected]
    report = energy_report(
        model, None, agents, args.episodes, args.seed, EnergyConstants(args.e_ac, args.e_mac, args.e_read)
    )
    out = Path(args.out) if args.out else folder
    atomic_write_json(out / "energy.json", report)
    title = f"{model.env_id}, agent {report['agent']}, {args.episodes} episodes"
    firing_rate_bars(report["layers"], report["totals"], report["spike_ts"], title, out / "energy_firing_rates.png")
    if args.raster:
        obs, _ = record_observations(model, model.env_id, report["agent"], 1, args.seed)
        trains = [t[:, :, :40] for t in model.actor.numpy_policy(report["agent"]).spike_trains(obs[:40])]
        spike_raster(trains, population_names(len(trains) - 2), title + ": first 40 actions", args.raster)
    if args.json:
        print(json.dumps(report))
        return 0
    for entry in report["agents"]:
        print(f"agent {entry['agent']}: {entry['episodes']['actions']} actions over {args.episodes} episodes")
        print(f"  {'population':<10} {'neurons':>8} {'rate':>7} {'SOPs/action':>12} {'dense MACs/step':>16}")
        for r in entry["layers"]:
            print(
                f"  {r['name']:<10} {r['neurons']:>8} {r['firing_rate']:>7.3f} "
                f"{r['sops_per_action']:>12.0f} {r['dense_macs_per_step']:>16.0f}"
            )
        t, x = entry["totals"], entry["totals"]["ratios"]
        print(
            f"  spiking: {t['sops_per_action']:.0f} SOPs + {t['host_macs_per_action']:.0f} host MACs = "
            f"{t['energy_spiking_pj'] / 1e3:.1f} nJ per action; with neuron updates "
            f"({t['neuron_macs_per_action']:.0f} MACs + {t['neuron_acs_per_action']:.0f} ACs) "
            f"{t['energy_spiking_with_neurons_pj'] / 1e3:.1f} nJ"
        )
        print(
            f"  dense baselines: this network run densely {t['energy_snn_dense_pj'] / 1e3:.1f} nJ "
            f"({x['snn_dense']:.1f}x; {x['snn_dense_with_neurons']:.1f}x with neuron updates on both), "
            f"same-size MLP actor {t['energy_mlp_pj'] / 1e3:.1f} nJ ({x['mlp']:.2f}x; {x['mlp_with_neurons']:.2f}x)"
        )
        print(f"  headline: {t['headline']}")
    raster = f", the raster to {args.raster}" if args.raster else ""
    print(
        f"constants: {args.e_ac} pJ per accumulate, {args.e_mac} pJ per MAC, {args.e_read} pJ per weight read; "
        f"wrote energy.json and energy_firing_rates.png to {out}{raster}"
    )
    return 0
