"""``qcsane attack`` (adversarial observations) and ``qcsane shift`` (dynamics shifts) of a trained agent."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from qcsane.cli.common import CLIError


def register(sub: argparse._SubParsersAction) -> None:
    from qcsane.studies.attacks import METHODS, OBJECTIVES
    from qcsane.studies.shifts import SHIFTS

    p = sub.add_parser(
        "attack",
        help="returns under adversarial observations within an eps-ball (SA-MDP attacks)",
        description="Deterministic episodes with the acting agent's normalised observation perturbed within "
        "||delta||_inf <= eps (normalised units, per dimension); the environment's state is untouched. "
        "Methods: random (uniform in the ball), mad (maximal action difference, projected gradient), critic "
        "(lower the agent's critics' value, projected gradient), rs and spsa (gradient-free, on --objective). "
        "Writes attack.json and attack.png; a rerun with the same settings computes only missing cells.",
    )
    p.add_argument("target", help="run directory (its model_best.pt) or model file")
    p.add_argument("--method", nargs="+", choices=METHODS, default=list(METHODS), help="attacks (default all)")
    p.add_argument("--eps", nargs="+", type=float, required=True, help="ball radii in normalised units, e.g. 0.05 0.1")
    p.add_argument("--steps", type=int, default=10, help="projected steps of mad, critic, spsa (default 10)")
    p.add_argument("--samples", type=int, default=16, help="rs candidates; spsa probe pairs per step (default 16)")
    p.add_argument("--objective", choices=OBJECTIVES, default="mad", help="what rs and spsa maximise (default mad)")
    p.add_argument("--episodes", type=int, default=5, help="episodes per cell (default 5)")
    p.add_argument("--seed", type=int, default=0, help="reset and attacker seeds (default 0)")
    p.add_argument("--agent", type=int, help="which agent (default: the selected one)")
    p.add_argument("--out", help="folder for attack.json and attack.png (default: next to the model)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=cmd_attack)

    s = sub.add_parser(
        "shift",
        help="returns under dynamics shifts: scaled masses, frictions, actuator gains (MuJoCo)",
        description="Deterministic episodes on the MuJoCo model with a field scaled for the whole episode "
        "and restored after it: mass (body_mass), friction (geom_friction), gain (actuator_gear). Writes "
        "shift.json and shift.png.",
    )
    s.add_argument("target", help="run directory (its model_best.pt) or model file")
    for name in SHIFTS:
        s.add_argument(f"--{name}", nargs="+", type=float, help=f"factors of the {name}, e.g. 0.5 0.75 1.25 1.5")
    s.add_argument("--episodes", type=int, default=5, help="episodes per cell (default 5)")
    s.add_argument("--seed", type=int, default=0, help="reset seeds (default 0)")
    s.add_argument("--agent", type=int, help="which agent (default: the selected one)")
    s.add_argument("--out", help="folder for shift.json and shift.png (default: next to the model)")
    s.add_argument("--json", action="store_true", help="print the result as one JSON object")
    s.set_defaults(func=cmd_shift)


def _load(args: argparse.Namespace) -> tuple[Any, Path, Path, int]:
    from qcsane.model import Model
    from qcsane.studies.robustness import resolve_model

    model_path, folder = resolve_model(args.target)
    model = Model.load(model_path, device="cpu")
    agent = model.selected if args.agent is None else args.agent
    if not 0 <= agent < model.config.n_agents:
        raise CLIError(f"--agent must be in 0..{model.config.n_agents - 1}, got {agent}")
    return model, model_path, Path(args.out) if args.out else folder, agent


def cmd_attack(args: argparse.Namespace) -> int:
    from qcsane.files import atomic_write_json
    from qcsane.studies.attacks import AttackSettings, attack_grid, check_attack, settings_record, strongest
    from qcsane.studies.plots import return_lines

    settings = AttackSettings(args.steps, args.samples, args.objective)
    check_attack(args.method, args.eps, args.episodes, settings)
    model, model_path, out, agent = _load(args)
    record = {
        "model": str(model_path),
        "env_id": model.env_id,
        **settings_record(settings, args.episodes, args.seed, agent),
    }
    path = out / "attack.json"
    done = []
    if path.exists():
        previous = json.loads(path.read_text())
        if previous.get("settings") == record:
            done = previous["cells"]

    def save(cells: list[dict]) -> None:  # after every cell: an interrupted grid keeps what it computed
        atomic_write_json(path, {"settings": record, "cells": cells})

    rows = attack_grid(
        model, model.env_id, args.method, args.eps, args.episodes, args.seed, agent, settings, done, save
    )
    result = {"settings": record, "cells": rows, "strongest": strongest(rows)}
    atomic_write_json(path, result)
    title = f"{model.env_id}, agent {agent}: attacks on the normalised observation (l_inf, eps per dimension)"
    return_lines(
        rows,
        "method",
        "eps",
        "eps (normalised units)",
        title,
        out / "attack.png",
    )
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{model.env_id}, agent {agent}, {args.episodes} episodes per cell; eps in normalised units (l_inf)")
    print(f"  {'method':<8} {'eps':>7} {'return':>9} {'kept':>6} {'max |delta|':>11}")
    for r in rows:
        print(
            f"  {r['method']:<8} {r['eps']:>7.3f} {r['mean_return']:>9.1f} {r['kept']:>6.2f} "
            f"{r['max_abs_perturbation']:>11.4f}"
        )
    for s in strongest(rows):
        free = "n/a" if s["gradient_free_return"] is None else f"{s['gradient_free_return']:.1f}"
        grad = "n/a" if s["gradient_return"] is None else f"{s['gradient_return']:.1f}"
        print(
            f"  strongest on {s['objective']} at eps {s['eps']:g}: {s['method']} ({s['mean_return']:.1f}; "
            f"gradient {grad}, gradient-free {free})"
        )
    print(f"wrote {path} and {out / 'attack.png'}")
    return 0


def cmd_shift(args: argparse.Namespace) -> int:
    from qcsane.files import atomic_write_json
    from qcsane.studies.plots import return_lines
    from qcsane.studies.shifts import SHIFTS, shift_grid

    shifts = {name: getattr(args, name) for name in SHIFTS if getattr(args, name)}
    if not shifts:
        raise CLIError("give at least one shift: --mass, --friction or --gain with factors")
    model, model_path, out, agent = _load(args)
    rows = shift_grid(model, model.env_id, shifts, args.episodes, args.seed, agent)
    result = {
        "model": str(model_path),
        "env_id": model.env_id,
        "agent": agent,
        "episodes": args.episodes,
        "cells": rows,
    }
    atomic_write_json(out / "shift.json", result)
    title = f"{model.env_id}, agent {agent}: dynamics shifts (field x factor, one episode each)"
    return_lines(rows, "shift", "factor", "factor", title, out / "shift.png")
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{model.env_id}, agent {agent}, {args.episodes} episodes per cell")
    for r in rows:
        print(f"  {r['shift']:<9} x{r['factor']:<5g} return {r['mean_return']:>9.1f}  kept {r['kept']:.2f}")
    print(f"wrote {out / 'shift.json'} and {out / 'shift.png'}")
    return 0
