"""``qcsane evaluate`` (deterministic test episodes of every agent, optional video) and ``qcsane info``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from qcsane.cli.common import CLIError, add_runtime_flags, runtime_from_args
from qcsane.rundir.layout import CONFIG, METRICS, MODEL_BEST, MODEL_LAST, POINTER
from qcsane.studies.defaults import EVALUATE


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="test every agent of a model or run with deterministic episodes")
    p.add_argument("model", help="model file, or a run directory (its model_best.pt)")
    p.add_argument(
        "--episodes", type=int, default=EVALUATE["episodes"], help="episodes per agent (default %(default)s)"
    )
    p.add_argument(
        "--seed", type=int, default=EVALUATE["seed"], help="seed of the episodes' resets (default %(default)s)"
    )
    p.add_argument("--env", help="evaluate on this environment id instead of the training one")
    p.add_argument(
        "--video", help="record the selected agent's first episode (the one in the table: same return) to this .mp4"
    )
    p.add_argument(
        "--quantize",
        choices=["int8", "int4"],
        help="also evaluate the model with its acting path quantised (qcsane.deploy.quantize) on the same "
        "episodes, and report the return it keeps",
    )
    p.add_argument(
        "--state-bits",
        type=int,
        help="with --quantize: also hold the LIF neurons' current and voltage in signed fixed point of this width",
    )
    p.add_argument(
        "--state-frac", type=int, default=8, help="fractional bits of --state-bits (default 8: resolution 1/256)"
    )
    p.add_argument("--json", action="store_true", help="also print one JSON object")
    add_runtime_flags(p, threads=False)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("info", help="summarise a run directory")
    p.add_argument("run", help="run directory")
    p.set_defaults(func=cmd_info)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from qcsane.algorithm import QCSANE
    from qcsane.evaluation import evaluate_agents, evaluation_episodes

    if args.episodes < 1:
        raise CLIError("--episodes must be at least 1")
    model = QCSANE.load(args.model, env=args.env, runtime=runtime_from_args(args))
    env_id = args.env or model.env_id
    n = model.config.n_agents
    recorder = None
    if args.video:
        from qcsane.studies.figures.video import ActionRecorder

        recorder = ActionRecorder(model.selected * args.episodes)  # the selected agent's first episode
    returns, lengths = evaluate_agents(model, env_id, args.episodes, args.seed, observer=recorder)
    for i in range(n):
        mark = " (selected)" if i == model.selected else ""
        print(
            f"agent {i}{mark}: return {returns[i].mean():.2f} +- {returns[i].std():.2f} "
            f"over {args.episodes} episodes, mean length {lengths[i].mean():.0f}"
        )
    if recorder is not None:
        from qcsane.studies.figures.video import record_video

        seed = evaluation_episodes(1, 1, args.seed)[0].seed
        ret = record_video(env_id, recorder.actions, args.video, seed, model.config.max_ep_len)
        print(
            f"video of the selected agent's first episode (return {ret:.2f}; "
            f"{returns[model.selected][0]:.2f} above) written to {args.video}"
        )
    summary = {"env": env_id, "selected": model.selected, "returns": returns.tolist()}
    summary |= {"mean": returns.mean(1).tolist(), "std": returns.std(1).tolist()}
    if args.state_bits is not None and not args.quantize:
        raise CLIError("--state-bits needs --quantize (the weights' format)")
    if args.quantize:
        from qcsane.deploy.quantize import quantize_actor, quantize_state

        scheme = quantize_actor(model, args.quantize)
        label = args.quantize
        if args.state_bits is not None:
            scheme = {**scheme, **quantize_state(model, args.state_bits, args.state_frac)}
            label += f" + state Q{args.state_bits - args.state_frac - 1}.{args.state_frac}"
        quantized, _ = evaluate_agents(model, env_id, args.episodes, args.seed)  # the same reset seeds
        for i in range(n):
            kept = quantized[i].mean() / returns[i].mean() if returns[i].mean() > 0 else float("nan")
            print(
                f"agent {i}, {label}: return {quantized[i].mean():.2f} +- {quantized[i].std():.2f} "
                f"on the same episodes; kept {100 * kept:.1f}% of the float32 return"
            )
        summary[args.quantize] = {"returns": quantized.tolist(), "mean": quantized.mean(1).tolist(), **scheme}
    if args.json:
        print(json.dumps(summary))
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from qcsane.config import Config
    from qcsane.files import read_csv
    from qcsane.rundir import latest

    run = Path(args.run)
    if not (run / CONFIG).exists():
        raise CLIError(f"{run} is not a run directory (no config.json)")
    info = json.loads((run / CONFIG).read_text())
    cfg = Config.from_dict(info["config"])
    print(f"run {run}: {info['env']['env_id']}, qcsane {info.get('qcsane_version')}, commit {info.get('git_commit')}")
    levels = f" {list(cfg.quantiles)}" if cfg.critic_loss.startswith("quantile") else ""
    print(
        f"  actor {cfg.actor}, {cfg.n_agents} agents, critic loss {cfg.critic_loss}{levels}, "
        f"activation {cfg.activation}, seed {cfg.seed}"
    )
    if (run / METRICS).exists():
        rows = read_csv(run / METRICS)
        if rows:
            best = max(rows, key=lambda r: float(r["eval_return_selected"]))
            last = rows[-1]
            budget = info.get("total_steps", cfg.total_steps)  # the last budget asked for (--total-steps)
            saved = latest(run)  # a run stopped inside an epoch is further than its last test round
            step = saved.step if saved is not None else int(last["step"])
            tested = "" if step == int(last["step"]) else f" (last test round at step {last['step']})"
            print(
                f"  {len(rows)} epochs, step {step} of {budget}{tested}, "
                f"{float(last['time_s']):.0f} s, {float(last['fps']):.0f} steps/s"
            )
            heldout = f", held-out {float(last['eval_return_heldout']):.2f}" if "eval_return_heldout" in last else ""
            print(
                f"  last test return {float(last['eval_return_selected']):.2f} (published metric: the selected "
                f"agent {last['selected_agent']} on its selection episodes{heldout}), "
                f"best {float(best['eval_return_selected']):.2f} at step {best['step']}"
            )
    for name in (MODEL_BEST, MODEL_LAST, POINTER):
        print(f"  {name}: {'yes' if (run / name).exists() else 'missing'}")
    from qcsane.rundir import describe, lock_state

    state, holder = lock_state(run)
    if state == "live" and holder is not None:
        print(f"  running now: held by {describe(holder)}")
    return 0
