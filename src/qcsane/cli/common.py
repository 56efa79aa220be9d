"""What several subcommands share: Config fields as flags, runtime flags, config files."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from qcsane.config import CHOICES, PRESETS, Config, epochs_for, field_docs
from qcsane.errors import QcsaneError
from qcsane.runtime import ACTING, BACKENDS, DEVICES, PRECISIONS, Runtime


class CLIError(QcsaneError):
    """A bad command line: printed as one line, exit status 2."""


def add_config_flags(parser: argparse.ArgumentParser) -> None:
    """Every Config field as a kebab-case flag; unset flags stay None so a base config shows through."""
    docs = field_docs()
    group = parser.add_argument_group("hyper-parameters (Config fields; defaults: the variant's, Table I)")
    for f in dataclasses.fields(Config):
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        help_text = docs.get(f.name, "") + f" (default {default})"
        if isinstance(default, bool):
            group.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        elif isinstance(default, tuple):
            item = float if isinstance(default[0], float) else int
            group.add_argument(flag, type=item, nargs="+", default=None, metavar="X", help=help_text)
        elif f.name in CHOICES:
            group.add_argument(flag, choices=CHOICES[f.name], default=None, help=help_text)
        else:
            group.add_argument(
                flag, type=type(default), default=None, metavar=type(default).__name__.upper(), help=help_text
            )


def config_flags_given(args: argparse.Namespace) -> list[str]:
    """The Config flags set on the command line."""
    return [
        "--" + f.name.replace("_", "-") for f in dataclasses.fields(Config) if getattr(args, f.name, None) is not None
    ]


def add_runtime_flags(parser: argparse.ArgumentParser, threads: bool = True) -> None:
    """--device, --backend, --precision (and --threads): how the math runs, not what it computes."""
    group = parser.add_argument_group("runtime (not part of the model)")
    group.add_argument("--device", choices=DEVICES, help="where to run (default auto: CUDA when available)")
    group.add_argument(
        "--backend",
        choices=BACKENDS,
        help="stacked: eager kernels; compiled: torch.compile'd kernels; "
        "compiled-update (default): the whole update torch.compile'd",
    )
    group.add_argument(
        "--precision",
        choices=PRECISIONS,
        help="fp32 (default, the paper's); bf16: mixed precision on the matrix units; tf32: CUDA only",
    )
    group.add_argument(
        "--acting", choices=ACTING, help="one action at a time: numpy (default, on a CPU copy) or torch (on the device)"
    )
    if threads:
        group.add_argument("--threads", type=int, help="torch CPU threads (default torch's; 1 for one run per core)")
    group.add_argument(
        "--portable",
        action="store_true",
        default=None,
        help="pin every kernel family to AVX2 (ATen, oneDNN, MKL, Inductor): bit for bit across CPU kinds, slower",
    )


def runtime_from_args(args: argparse.Namespace, base: Runtime | None = None) -> Runtime:
    """The runtime flags over ``base`` (default: the defaults)."""
    threads = getattr(args, "threads", None)
    if threads is not None and threads < 1:
        raise CLIError("--threads must be at least 1")
    portable = getattr(args, "portable", None)  # its pins were set before torch loaded (cli.main)
    return (base or Runtime()).replace(
        device=args.device,
        backend=args.backend,
        precision=args.precision,
        threads=threads,
        acting=args.acting,
        portable=portable,
    )


def load_config_file(path: str) -> dict[str, Any]:
    """A mapping of Config fields from YAML or JSON (a run's config.json works too)."""
    p = Path(path)
    if not p.exists():
        raise CLIError(f"config file {path} does not exist")
    try:
        with open(p) as fh:  # a stream: a YAML error names the file
            if p.suffix in (".yaml", ".yml"):
                import yaml

                data = yaml.safe_load(fh) or {}
            else:
                data = json.load(fh)
    except Exception as exc:
        raise CLIError(f"cannot parse config file {path}: {' '.join(str(exc).split())}") from exc
    if isinstance(data, dict) and "config" in data and isinstance(data["config"], dict):
        data = data["config"]  # a run's config.json
    if not isinstance(data, dict):
        raise CLIError(f"config file {path} must hold a mapping of Config fields")
    return data


def config_from_args(args: argparse.Namespace) -> tuple[Config, Runtime]:
    """Variant preset < --config file < flags; the runtime from its flags."""
    values: dict[str, Any] = dict(PRESETS[args.variant or "qc-sane"])
    if args.config:
        values.update(load_config_file(args.config))
    for f in dataclasses.fields(Config):
        v = getattr(args, f.name, None)
        if v is not None:
            values[f.name] = tuple(v) if isinstance(v, list) else v
    if getattr(args, "total_steps", None) is not None:
        values["epochs"] = epochs_for(args.total_steps, values.get("steps_per_epoch", Config.steps_per_epoch))
    return Config.from_dict(values), runtime_from_args(args)


def command_line(args: argparse.Namespace) -> str:
    """This invocation as one line: time and the qcsane command."""
    import shlex
    import time

    return f"{time.strftime('%Y-%m-%d %H:%M:%S')}  qcsane {shlex.join(getattr(args, 'argv', []))}"


def record_command(folder: str | Path, args: argparse.Namespace) -> None:
    """Append this command line to ``folder/commands.log`` (what ``qcsane report`` lists)."""
    from qcsane.studies.analysis.report import COMMANDS

    path = Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    with open(path / COMMANDS, "a") as fh:
        fh.write(command_line(args) + "\n")


def add_untrained_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--allow-untrained",
        action="store_true",
        help="use a model that has had no gradient update (refused by default: it is the untrained network)",
    )


def check_trained(model: Any, path: str | Path, allow_untrained: bool) -> None:
    """Say which model a study or export uses (its step and gradient updates, on stderr: --json stays JSON),
    and refuse one with no update unless ``allow_untrained``."""
    steps = "unknown" if model.steps_trained is None else model.steps_trained
    updates = "unknown" if model.updates is None else model.updates
    print(f"model {path}: step {steps}, {updates} gradient updates, agent {model.selected} selected", file=sys.stderr)
    if model.updates == 0 and not allow_untrained:
        raise CLIError(
            f"{path} has had no gradient update (step {steps}): it is the untrained network; "
            "use a later model, or pass --allow-untrained to use it anyway"
        )
