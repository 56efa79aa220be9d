"""``qcsane attack`` (adversarial observations) and ``qcsane shift`` (dynamics shifts) of a trained agent."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from qcsane.cli.common import CLIError

if TYPE_CHECKING:
    from qcsane.studies.subject import Subject


def register(sub: argparse._SubParsersAction) -> None:
    from qcsane.studies.attacks import METHODS, OBJECTIVES
    from qcsane.studies.defaults import ATTACK, SHIFT
    from qcsane.studies.shifts import SHIFTS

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
    p.add_argument("--method", nargs="+", choices=METHODS, default=ATTACK["methods"], help="attacks (default all)")
    p.add_argument(
        "--eps", nargs="+", type=float, default=ATTACK["eps"], help="ball radii, normalised units (%(default)s)"
    )
    p.add_argument("--steps", type=int, default=ATTACK["steps"], help="steps of mad, critic, spsa (%(default)s)")
    p.add_argument("--samples", type=int, default=ATTACK["samples"], help="rs candidates; spsa probes (%(default)s)")
    p.add_argument("--objective", choices=OBJECTIVES, default=ATTACK["objective"], help="rs and spsa's (%(default)s)")
    p.add_argument("--episodes", type=int, default=ATTACK["episodes"], help="episodes per cell (%(default)s)")
    p.add_argument("--seed", type=int, default=ATTACK["seed"], help="reset and attacker seeds (%(default)s)")
    sarsa = p.add_argument_group("robust Sarsa (method sarsa, objective sarsa)")
    sarsa.add_argument(
        "--sarsa-episodes", type=int, default=ATTACK["sarsa_episodes"], help="episodes Q learns from (%(default)s)"
    )
    sarsa.add_argument(
        "--sarsa-iterations", type=int, default=ATTACK["sarsa_iterations"], help="minibatch steps (%(default)s)"
    )
    sarsa.add_argument(
        "--sarsa-eps", type=float, default=ATTACK["sarsa_eps"], help="regulariser's action ball / bound (%(default)s)"
    )
    sarsa.add_argument("--sarsa-reg", type=float, default=ATTACK["sarsa_reg"], help="its weight (%(default)s)")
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


def _load(args: argparse.Namespace) -> Subject:
    """The model (its best, or with --match the nearest snapshot), the agent and the output folder."""
    from qcsane.studies.matched import MATCHED, nearest_snapshot
    from qcsane.studies.robustness import resolve_model
    from qcsane.studies.subject import Subject

    context: dict[str, Any] = {}
    if args.match is None:
        model_path, folder = resolve_model(args.target)
    else:
        if not Path(args.target).is_dir():
            raise CLIError(f"--match needs a run directory (its snapshots), got {args.target}")
        model_path, matched = nearest_snapshot(Path(args.target), args.match)
        folder, context = Path(args.target) / MATCHED, {"matched": matched}
    subject = Subject.load(model_path, Path(args.out) if args.out else folder, args.agent, context)
    subject.out.mkdir(parents=True, exist_ok=True)
    return subject


def cmd_attack(args: argparse.Namespace) -> int:
    from qcsane.studies.attacks import AttackSettings, check_attack, run_attack
    from qcsane.studies.robust_sarsa import SarsaSettings

    params = {
        "eps": args.eps,
        "methods": args.method,
        "steps": args.steps,
        "samples": args.samples,
        "objective": args.objective,
        "episodes": args.episodes,
        "seed": args.seed,
        "sarsa_episodes": args.sarsa_episodes,
        "sarsa_iterations": args.sarsa_iterations,
        "sarsa_eps": args.sarsa_eps,
        "sarsa_reg": args.sarsa_reg,
    }
    check_attack(args.method, args.eps, args.episodes, AttackSettings(args.steps, args.samples, args.objective))
    SarsaSettings.from_params(params)
    subject = _load(args)
    result = run_attack(subject, params)
    if args.json:
        print(json.dumps(result))
        return 0
    rows = result["cells"]
    head = f"{subject.model.env_id}, agent {subject.agent}, {args.episodes} episodes per cell"
    print(f"{head}; eps in normalised units (l_inf)")
    print(f"  {'method':<8} {'eps':>7} {'return':>9} {'kept':>6} {'max |delta|':>11}")
    for r in rows:
        print(
            f"  {r['method']:<8} {r['eps']:>7.3f} {r['mean_return']:>9.1f} {r['kept']:>6.2f} "
            f"{r['max_abs_perturbation']:>11.4f}"
        )
    for s in result["strongest"]:
        free = "n/a" if s["gradient_free_return"] is None else f"{s['gradient_free_return']:.1f}"
        grad = "n/a" if s["gradient_return"] is None else f"{s['gradient_return']:.1f}"
        print(
            f"  strongest on {s['objective']} at eps {s['eps']:g}: {s['method']} ({s['mean_return']:.1f}; "
            f"gradient {grad}, gradient-free {free})"
        )
    fit = next((r["sarsa"] for r in rows if "sarsa" in r), None)
    if fit is not None:
        print(
            f"  robust Sarsa's Q: {fit['transitions']:.0f} transitions, TD loss {fit['td_loss']:.3g}; at the episodes' "
            f"first step Q {fit['q_start']:.1f}, discounted return obtained {fit['discounted_return_start']:.1f}"
        )
    print(f"wrote {subject.out / 'attack.json'} and {subject.out / 'attack.png'}")
    return 0


def cmd_shift(args: argparse.Namespace) -> int:
    from qcsane.studies.shifts import KINDS, run_shift, shift_label

    shifts = {name: getattr(args, name) for name in KINDS if getattr(args, name)}
    if not shifts:
        raise CLIError("give at least one shift: --mass, --friction or --gain with factors, or --action-noise")
    subject = _load(args)
    params = {**shifts, "episodes": args.episodes, "seed": args.seed}
    result = run_shift(subject, params)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{subject.model.env_id}, agent {subject.agent}, {args.episodes} episodes per cell")
    for r in result["cells"]:
        print(f"  {shift_label(r['shift'], r['factor']):<22} return {r['mean_return']:>9.1f}  kept {r['kept']:.2f}")
    print(f"wrote {subject.out / 'shift.json'} and {subject.out / 'shift.png'}")
    return 0
