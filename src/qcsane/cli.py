"""The ``qcsane`` command: one thin function per subcommand."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from qcsane.config import PRESETS, Config, field_docs


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


# ---------------------------------------------------------------------------- config flags
def add_config_flags(parser: argparse.ArgumentParser) -> None:
    """Every Config field as a kebab-case flag; unset flags stay None so a base config shows through."""
    docs = field_docs()
    group = parser.add_argument_group("hyper-parameters (Config fields; defaults from the variant)")
    for f in dataclasses.fields(Config):
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        help_text = docs.get(f.name, "") + f" (default {default})"
        if isinstance(default, bool):
            group.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        elif isinstance(default, tuple):
            item = float if isinstance(default[0], float) else int
            group.add_argument(flag, type=item, nargs="+", default=None, metavar="X", help=help_text)
        else:
            group.add_argument(
                flag, type=type(default), default=None, metavar=type(default).__name__.upper(), help=help_text
            )


def load_config_file(path: str) -> dict[str, Any]:
    p = Path(path)
    if not p.exists():
        raise CLIError(f"config file {path} does not exist")
    text = p.read_text()
    try:
        if p.suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text) or {}
        else:
            data = json.loads(text)
    except Exception as exc:
        raise CLIError(f"cannot parse config file {path}: {exc}") from exc
    if isinstance(data, dict) and "config" in data and isinstance(data["config"], dict):
        data = data["config"]  # a run's config.json
    if not isinstance(data, dict):
        raise CLIError(f"config file {path} must hold a mapping of Config fields")
    return data


def config_from_args(args: argparse.Namespace) -> Config:
    """Variant preset < --config file < flags."""
    values: dict[str, Any] = dict(PRESETS[args.variant])
    if args.config:
        values.update(load_config_file(args.config))
    for f in dataclasses.fields(Config):
        v = getattr(args, f.name, None)
        if v is not None:
            values[f.name] = tuple(v) if isinstance(v, list) else v
    if getattr(args, "total_steps", None) is not None:
        steps = values.get("steps_per_epoch", Config.steps_per_epoch)
        values["epochs"] = max(1, -(-args.total_steps // steps))
    return Config.from_dict(values)


# ---------------------------------------------------------------------------- subcommands
def cmd_train(args: argparse.Namespace) -> int:
    from qcsane.agent import QCSANE
    from qcsane.envs import check_env_id
    from qcsane.train import Trainer

    out = Path(args.out)
    if args.threads is not None:
        if args.threads < 1:
            raise CLIError("--threads must be at least 1")
        import torch

        torch.set_num_threads(args.threads)
    if args.resume:
        run = Path(args.resume)
        info_file = run / "config.json"
        if not info_file.exists():
            raise CLIError(f"cannot resume: {run} has no config.json")
        info = json.loads(info_file.read_text())
        config = Config.from_dict(info["config"])
        if args.device:
            config = config.replace(device=args.device)
        env_id, out = info["env"]["env_id"], run
    else:
        if not args.env:
            raise CLIError("--env is required (e.g. --env Walker2d-v5)")
        config = config_from_args(args)
        env_id = args.env
        check_env_id(env_id)
    agent = QCSANE(env_id, config)
    trainer = Trainer(
        agent,
        run_dir=out,
        progress=not args.no_progress,
        resume=bool(args.resume),
        overwrite=args.overwrite,
        tensorboard=not args.no_tensorboard,
    )
    total = args.total_steps if args.total_steps is not None else config.total_steps
    trainer.run(total)
    if trainer.rows:
        last = trainer.rows[-1]
        print(
            f"done: step {last['step']}, selected agent {last['selected_agent']}, "
            f"test return {last['eval_return_selected']:.2f} (best {trainer.best_return:.2f}); run directory {out}"
        )
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from qcsane.agent import QCSANE
    from qcsane.evaluation import Episode, episode_seed, run_episodes

    agent = QCSANE.load(args.model, device=args.device)
    env_id = args.env or agent.env_id
    if args.env:
        agent = QCSANE.load(args.model, device=args.device, env=env_id)
    if args.episodes < 1:
        raise CLIError("--episodes must be at least 1")
    seeds = [episode_seed(args.seed, 2, j) for j in range(args.episodes)]
    n = agent.config.n_agents
    episodes = [Episode(i, s) for i in range(n) for s in seeds]
    returns, lengths = run_episodes(agent, env_id, episodes, agent.config.max_ep_len)
    returns = returns.reshape(n, args.episodes)
    for i in range(n):
        mark = " (selected)" if i == agent.selected else ""
        print(
            f"agent {i}{mark}: return {returns[i].mean():.2f} +- {returns[i].std():.2f} "
            f"over {args.episodes} episodes, mean length {lengths.reshape(n, -1)[i].mean():.0f}"
        )
    if args.video:
        from qcsane.video import record_video

        ret = record_video(agent, env_id, args.video, seed=seeds[0])
        print(f"video of the selected agent (return {ret:.2f}) written to {args.video}")
    if args.json:
        print(
            json.dumps(
                {
                    "env": env_id,
                    "selected": agent.selected,
                    "returns": returns.tolist(),
                    "mean": returns.mean(1).tolist(),
                    "std": returns.std(1).tolist(),
                }
            )
        )
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from qcsane.logger import read_csv

    run = Path(args.run)
    if not (run / "config.json").exists():
        raise CLIError(f"{run} is not a run directory (no config.json)")
    info = json.loads((run / "config.json").read_text())
    cfg = info["config"]
    print(f"run {run}: {info['env']['env_id']}, qcsane {info.get('qcsane_version')}, commit {info.get('git_commit')}")
    print(
        f"  actor {cfg['actor']}, {cfg['n_agents']} agents, critic loss {cfg['critic_loss']} "
        f"{cfg['quantiles'] if cfg['critic_loss'].startswith('quantile') else ''}, activation {cfg['activation']}, "
        f"seed {cfg['seed']}"
    )
    if (run / "metrics.csv").exists():
        rows = read_csv(run / "metrics.csv")
        if rows:
            best = max(rows, key=lambda r: float(r["eval_return_selected"]))
            last = rows[-1]
            print(
                f"  {len(rows)} epochs, step {last['step']} of {cfg['epochs'] * cfg['steps_per_epoch']}, "
                f"{float(last['time_s']):.0f} s, {float(last['fps']):.0f} steps/s"
            )
            print(
                f"  last test return {float(last['eval_return_selected']):.2f} (agent {last['selected_agent']}), "
                f"best {float(best['eval_return_selected']):.2f} at step {best['step']}"
            )
    for name in ("model_best.pt", "model_last.pt", "checkpoint.json"):
        print(f"  {name}: {'yes' if (run / name).exists() else 'missing'}")
    return 0


# ---------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="qcsane", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train QC_SANE or an ablation on a Gymnasium environment")
    p.add_argument("--env", help="Gymnasium id with Box spaces, e.g. Walker2d-v5")
    p.add_argument("--variant", default="qc-sane", choices=list(PRESETS), help="named preset (default qc-sane)")
    p.add_argument("--config", help="YAML or JSON file of Config fields (a base; flags override it)")
    p.add_argument("--out", default="runs/qcsane", help="run directory (default runs/qcsane)")
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.add_argument("--overwrite", action="store_true", help="delete an existing run directory first")
    p.add_argument("--total-steps", type=int, help="environment steps (sets epochs; the run stops there)")
    p.add_argument("--no-progress", action="store_true", help="no live progress display")
    p.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard events")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's; 1 for one run per core)")
    add_config_flags(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="test every agent of a model or run with deterministic episodes")
    p.add_argument("model", help="model file or run directory (uses model_best.pt)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--env", help="evaluate on this environment id instead of the training one")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"])
    p.add_argument("--video", help="record the selected agent's first episode to this .mp4")
    p.add_argument("--json", action="store_true", help="also print one JSON object")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("info", help="summarise a run directory")
    p.add_argument("run")
    p.set_defaults(func=cmd_info)

    from qcsane.cli_extra import register

    register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from qcsane.train import TrainingError

    try:
        return int(args.func(args) or 0)
    except (CLIError, ValueError, TrainingError) as exc:  # ConfigError, EnvError, ModelError are ValueErrors
        print(f"qcsane {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"qcsane {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
