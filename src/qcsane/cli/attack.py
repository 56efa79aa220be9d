"""``qcsane attack`` (adversarial observations) and ``qcsane shift`` (dynamics shifts) of a trained agent."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qcsane.cli.common import CLIError, add_untrained_flag, check_trained

if TYPE_CHECKING:
    from qcsane.studies.attacks.subject import Subject


def register(sub: argparse._SubParsersAction) -> None:
    from qcsane.studies.defaults import ATTACK, METHODS, OBJECTIVES, SHIFT, SHIFTS, STANDARD_EPS

    standard = ", ".join(f"{k} {v:g}" for k, v in STANDARD_EPS.items())

    p = sub.add_parser(
        "attack",
        help="returns under adversarial observations within an eps-ball (SA-MDP attacks)",
        description="Deterministic episodes with the acting agent's normalised observation perturbed within "
        "||delta||_inf <= eps (normalised units, per dimension); the environment's state is untouched. "
        "Methods: random (uniform in the ball), mad (maximal action difference, projected gradient), critic "
        "(lower the agent's critics' value, projected gradient), sarsa (robust Sarsa: the same on the policy's own "
        "Q, learned first from its clean episodes), rs and spsa (gradient-free, on --objective). "
        "Writes attack.json and attack.png; a rerun with the same settings computes only missing cells.",
    )
    p.add_argument("target", help="run directory (its model_best.pt) or model file")
    p.add_argument(
        "--protocol",
        choices=("default", "field"),
        default="default",
        help="the defaults of the flags below: qcsane's quick grid, or the SA-DDPG / ATLA protocol (the env's "
        "standard eps with 0.5x and 1.5x, 20 episodes, PGD 20 steps x 4 restarts, rs 80 samples, spsa 2 probe pairs "
        "x 20 steps: the same 80 evaluations per action; robust Sarsa scanned over 2 x 2 regularisers); a flag "
        "given explicitly wins",
    )
    p.add_argument("--method", nargs="+", choices=METHODS, help="attacks (default all)")
    p.add_argument(
        "--eps",
        nargs="+",
        help=f"ball radii, normalised units: numbers, 'standard' (the env's: {standard}) or '<k>x' (k times it); "
        f"default {' '.join(map(str, ATTACK['eps']))}",
    )
    p.add_argument("--steps", type=int, help=f"steps of mad, critic, sarsa, spsa ({ATTACK['steps']})")
    p.add_argument("--restarts", type=int, help=f"random starts of mad, critic, sarsa ({ATTACK['restarts']})")
    p.add_argument("--samples", type=int, help=f"rs candidates; spsa probes ({ATTACK['samples']})")
    p.add_argument(
        "--spsa-samples",
        type=int,
        help="spsa's probe pairs per step, if not --samples (field protocol: 2, PGD's budget of 80 at 20 steps)",
    )
    p.add_argument("--objective", choices=OBJECTIVES, help=f"rs and spsa's ({ATTACK['objective']})")
    p.add_argument("--episodes", type=int, help=f"episodes per cell ({ATTACK['episodes']})")
    p.add_argument("--seed", type=int, help=f"reset and attacker seeds ({ATTACK['seed']})")
    sarsa = p.add_argument_group("robust Sarsa (method sarsa, objective sarsa); several values scan every pair")
    sarsa.add_argument("--sarsa-episodes", type=int, help=f"episodes Q learns from ({ATTACK['sarsa_episodes']})")
    sarsa.add_argument("--sarsa-iterations", type=int, help=f"minibatch steps ({ATTACK['sarsa_iterations']})")
    sarsa.add_argument(
        "--sarsa-eps", nargs="+", type=float, help=f"regulariser's action ball / bound ({ATTACK['sarsa_eps']})"
    )
    sarsa.add_argument("--sarsa-reg", nargs="+", type=float, help=f"its weight ({ATTACK['sarsa_reg']})")
    _add_output_flags(p, "attack")
    p.set_defaults(func=cmd_attack)

    s = sub.add_parser(
        "shift",
        help="returns under dynamics shifts: scaled masses, frictions, actuator gains (MuJoCo); actuator noise",
        description="Deterministic episodes on the MuJoCo model with a field scaled for the whole episode "
        "and restored after it: mass (body_mass), friction (geom_friction), gain (actuator_gear); and Gaussian "
        "actuator noise (--action-noise, any environment). Writes "
        "shift.json and shift.png.",
    )
    s.add_argument("target", help="run directory (its model_best.pt) or model file")
    for name in SHIFTS:
        s.add_argument(f"--{name}", nargs="+", type=float, help=f"factors of the {name}, e.g. 0.5 0.75 1.25 1.5")
    s.add_argument(
        "--action-noise", nargs="+", type=float, help="Gaussian actuator noise, std / action bound, e.g. 0.1 0.2 0.3"
    )
    s.add_argument("--episodes", type=int, default=SHIFT["episodes"], help="episodes per cell (%(default)s)")
    s.add_argument("--seed", type=int, default=SHIFT["seed"], help="reset seeds (%(default)s)")
    _add_output_flags(s, "shift")
    s.set_defaults(func=cmd_shift)


def _add_output_flags(p: argparse.ArgumentParser, name: str) -> None:
    """--agent, --out, --json: the same for both commands (files NAME.json and NAME.png)."""
    p.add_argument("--agent", type=int, help="which agent (default: the selected one)")
    p.add_argument("--out", help=f"folder for {name}.json and {name}.png (default: next to the model)")
    p.add_argument(
        "--match",
        type=float,
        metavar="RETURN",
        help="the run's snapshot whose held-out return is nearest RETURN instead of its best model (out: RUN/matched)",
    )
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    add_untrained_flag(p)


def _load(args: argparse.Namespace) -> Subject:
    """The model (its best, or with --match the nearest snapshot), the agent and the output folder."""
    from qcsane.rundir.matched import MATCHED, nearest_snapshot
    from qcsane.rundir.zoo import resolve_model, study_context
    from qcsane.studies.attacks.subject import Subject

    context: dict[str, Any] = {}
    if args.match is None:
        model_path, folder = resolve_model(args.target)
        context = study_context(args.target)  # a matched zoo entry: what matched, as --match records it
    else:
        if not Path(args.target).is_dir():
            raise CLIError(f"--match needs a run directory (its snapshots), got {args.target}")
        model_path, matched = nearest_snapshot(Path(args.target), args.match)
        folder, context = Path(args.target) / MATCHED, {"matched": matched}
    subject = Subject.load(model_path, Path(args.out) if args.out else folder, args.agent, context)
    check_trained(subject.model, model_path, args.allow_untrained)
    subject.out.mkdir(parents=True, exist_ok=True)
    return subject


def attack_params(args: argparse.Namespace) -> dict[str, Any]:
    """The study's settings: the protocol's defaults, then the flags given."""
    from qcsane.studies.defaults import ATTACK, ATTACK_FIELD

    base = ATTACK_FIELD if args.protocol == "field" else ATTACK
    flags = {"methods": args.method, "eps": args.eps, **{k: getattr(args, k, None) for k in base if k != "methods"}}
    params = {k: base[k] if flags.get(k) is None else flags[k] for k in base if k != "model"}
    for key in ("sarsa_eps", "sarsa_reg"):  # one value is a setting, several a scan
        if isinstance(params[key], list) and len(params[key]) == 1:
            params[key] = params[key][0]
    return params


def cmd_attack(args: argparse.Namespace) -> int:
    from qcsane.studies.attacks.methods import check_attack
    from qcsane.studies.attacks.protocol import resolve_eps, run_attack, sarsa_scan, settings_of

    params = attack_params(args)
    settings = settings_of(params)
    check_attack(params["methods"], resolve_eps(params["eps"], None), params["episodes"], settings)
    sarsa_scan(params)
    subject = _load(args)
    result = run_attack(subject, params)
    if args.json:
        print(json.dumps(result))
        return 0
    rows = result["cells"]
    from qcsane.studies.figures.tables import count

    head = f"{subject.model.env_id}, agent {subject.agent}, {count(params['episodes'], 'episode')} per cell"
    print(f"{head} on the reset seeds of `qcsane evaluate --seed {params['seed']}` (the clean row is its return)")
    print("  eps in normalised units (l_inf)")
    print(f"  {'method':<16} {'eps':>7} {'return':>9} {'kept':>6} {'max |delta|':>11} {'changed':>8} {'no grad':>8}")
    for r in rows:
        share = lambda v: "—" if v is None else f"{100 * v:.0f}%"  # noqa: E731
        print(
            f"  {r['method']:<16} {r['eps']:>7.3f} {r['mean_return']:>9.1f} {r['kept']:>6.2f} "
            f"{r['max_abs_perturbation']:>11.4f} {share(r.get('changed_fraction')):>8} "
            f"{share(r.get('zero_gradient_fraction')):>8}"
        )
    for s in result["strongest"]:
        free = "n/a" if s["gradient_free_return"] is None else f"{s['gradient_free_return']:.1f}"
        grad = "n/a" if s["gradient_return"] is None else f"{s['gradient_return']:.1f}"
        print(
            f"  strongest on {s['objective']} at eps {s['eps']:g}: {s['method']} ({s['mean_return']:.1f}; "
            f"gradient {grad}, gradient-free {free})"
        )
    for m in result["masking"]:
        if m["gradient_free_stronger"]:
            print(
                f"  eps {m['eps']:g}: a gradient-free attack with no larger budget beat every gradient attack "
                f"({m['gradient_free_return']:.1f} < {m['gradient_return']:.1f}): a sign of gradient masking"
            )
    fits = {json.dumps(r["sarsa"]["settings"]): r["sarsa"] for r in rows if "sarsa" in r}
    for fit in fits.values():
        setting = f"eps {fit['settings']['action_eps']:g}, reg {fit['settings']['reg']:g}"
        print(
            f"  robust Sarsa's Q ({setting}): {fit['transitions']:.0f} transitions, TD loss {fit['td_loss']:.3g}"
            f"{'' if fit.get('converged', True) else ' (NOT converged)'}; at the episodes' first step Q "
            f"{fit['q_start']:.1f}, discounted return obtained {fit['discounted_return_start']:.1f}"
        )
    print(f"wrote {subject.out / 'attack.json'} and {subject.out / 'attack.png'}")
    return 0


def cmd_shift(args: argparse.Namespace) -> int:
    from qcsane.studies.paper.shifts import KINDS, run_shift, shift_label

    shifts = {name: getattr(args, name) for name in KINDS if getattr(args, name)}
    if not shifts:
        raise CLIError("give at least one shift: --mass, --friction or --gain with factors, or --action-noise")
    subject = _load(args)
    params = {**shifts, "episodes": args.episodes, "seed": args.seed}
    result = run_shift(subject, params)
    if args.json:
        print(json.dumps(result))
        return 0
    from qcsane.studies.figures.tables import count

    print(
        f"{subject.model.env_id}, agent {subject.agent}, {count(args.episodes, 'episode')} per cell on the reset "
        f"seeds of `qcsane evaluate --seed {args.seed}` (the clean row is its return)"
    )
    for r in result["cells"]:
        print(f"  {shift_label(r['shift'], r['factor']):<22} return {r['mean_return']:>9.1f}  kept {r['kept']:.2f}")
    print(f"wrote {subject.out / 'shift.json'} and {subject.out / 'shift.png'}")
    return 0
