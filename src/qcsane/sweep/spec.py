"""A sweep is data: a YAML spec, expanded into trials with deterministic directory names.

Top-level keys: ``out`` (the sweep's directory, relative to the spec file or absolute),
``base`` (Config fields shared by every trial, ``variant`` for a preset and
``total_steps`` for a budget that is not a whole number of epochs), ``grid`` (field ->
list of values; the trials are the cross product), ``runtime`` (Runtime fields: backend,
precision, device, acting), ``resources`` (per trial: ``cpus``, ``gpus``), ``studies``
(``evaluate`` and ``robustness`` with their command's flags as a mapping), ``retries``
(default 1), ``snapshots`` (true: every trial keeps each epoch's model in ``models/``, for
studies that compare models at matched quality), ``smoke`` (the same keys again, overriding these: the spec's tiny form,
selected with ``--smoke``) and ``extends`` (another spec file whose keys this one
overrides, e.g. Fig. 5's robustness study over Fig. 4's trials).

Overriding (``extends``, ``smoke``): mappings are merged one level deep (``grid.seed``
replaces one field, ``grid.quantiles: null`` removes an inherited one), except ``studies``,
which is replaced whole; other keys are replaced.
"""

from __future__ import annotations

import copy
import itertools
import os
import warnings
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from qcsane.config import PRESETS, Config, epochs_for
from qcsane.errors import ConfigError
from qcsane.runtime import Runtime
from qcsane.studies import defaults

TOP_KEYS = ("extends", "out", "base", "grid", "runtime", "resources", "studies", "retries", "snapshots", "smoke")
NAMED = ("env", "variant", "seed")  # the grid fields that make the fixed part of a trial's path
RUNTIME_KEYS = ("device", "backend", "precision", "acting", "portable")
RESOURCE_KEYS = ("cpus", "gpus")
STUDY_KEYS: dict[str, dict[str, Any]] = {
    "evaluate": defaults.EVALUATE,
    "robustness": defaults.ROBUSTNESS,
    "attack": defaults.ATTACK,
    "shift": defaults.SHIFT,
}
"""Every study a trial can run after training, with its settings' defaults (those of its command)."""


class SpecError(ConfigError):
    """A sweep spec is invalid; the message names the offending key."""


def _format(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "_".join(_format(v) for v in value)
    return str(value)


@dataclass(frozen=True)
class Trial:
    """One training run of a sweep and the studies after it."""

    dir: str
    """Path relative to the sweep's ``out``: env/variant[/field=value...]/seed<N>."""
    env: str
    variant: str
    config: dict[str, Any]
    """The full Config (preset, base, grid values) as a mapping."""
    total_steps: int
    settings: dict[str, Any]
    """The grid values that make this trial (for tables)."""


@dataclass
class Spec:
    """A parsed, validated sweep spec."""

    path: Path
    out: Path
    base: dict[str, Any]
    grid: dict[str, list[Any]]
    runtime: Runtime
    resources: dict[str, float] = field(default_factory=lambda: {"cpus": 1, "gpus": 0})
    studies: dict[str, dict[str, Any]] = field(default_factory=dict)
    retries: int = 1
    smoke: bool = False
    snapshots: bool = False

    # ------------------------------------------------------------------ trials
    def trials(self) -> list[Trial]:
        """The cross product of the grid, in spec order, each with its deterministic directory."""
        keys = list(self.grid)
        extra = [k for k in keys if k not in NAMED]
        out: list[Trial] = []
        for values in itertools.product(*(self.grid[k] for k in keys)):
            settings = dict(zip(keys, values))
            merged = {**self.base, **settings}
            env = merged.pop("env", None)
            variant = merged.pop("variant", "qc-sane")
            total = merged.pop("total_steps", None)
            if not isinstance(env, str) or not env:
                raise SpecError("base.env or grid.env: every trial needs a Gymnasium id")
            if variant not in PRESETS:
                raise SpecError(f"variant: {variant!r} is not one of {', '.join(PRESETS)}")
            try:
                config = Config.from_dict({**PRESETS[variant], **merged})
                if total is not None:
                    if isinstance(total, bool) or not isinstance(total, int) or total < 1:
                        raise ConfigError(f"total_steps must be a positive integer, got {total!r}")
                    config = config.replace(epochs=epochs_for(total, config.steps_per_epoch))
            except ConfigError as exc:
                raise SpecError(f"{_where(str(exc), settings)}: {exc}") from None
            parts = [env, variant] + [f"{k}={_format(settings[k])}" for k in extra]
            parts.append(f"seed{config.seed}")
            bad = [p for p in parts if "/" in p or p in ("", ".", "..")]
            if bad:
                raise SpecError(f"grid: values {bad} cannot name a directory")
            out.append(Trial("/".join(parts), env, variant, config.to_dict(), total or config.total_steps, settings))
        dirs = [t.dir for t in out]
        if len(set(dirs)) != len(dirs):
            dup = sorted({d for d in dirs if dirs.count(d) > 1})
            raise SpecError(f"grid: several trials would share the directory {dup[0]}")
        return out


def _where(message: str, settings: dict[str, Any]) -> str:
    """'grid.<field>' or 'base.<field>' for a Config error that starts with the field's name."""
    name = message.split(" ", 1)[0]
    return f"grid.{name}" if name in settings else f"base.{name}"


# ---------------------------------------------------------------------- parsing
def _mapping(value: Any, key: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise SpecError(f"{key}: must be a mapping, got {type(value).__name__}")
    return dict(value)


def _merge(data: dict[str, Any], over: dict[str, Any], where: str) -> dict[str, Any]:
    """``data`` with the keys of ``over`` laid over it (mappings merged one level deep, but studies)."""
    out = copy.deepcopy(data)
    for key, value in over.items():
        if key not in TOP_KEYS or key in ("smoke", "extends"):
            allowed = ", ".join(k for k in TOP_KEYS if k not in ("smoke", "extends"))
            raise SpecError(f"{where}{key}: unknown key; allowed: {allowed}")
        if isinstance(value, dict) and isinstance(out.get(key), dict) and key != "studies":
            merged = {**out[key], **value}
            out[key] = {k: v for k, v in merged.items() if v is not None}  # null removes an inherited key
        else:
            out[key] = value
    return out


def parse_spec(data: Any, path: str | Path = "sweep.yaml", smoke: bool = False) -> Spec:
    """Validate a spec mapping (as loaded from YAML); every error names its key."""
    path = Path(path)
    if not isinstance(data, dict):
        raise SpecError(f"{path}: a sweep spec must be a mapping with the keys {', '.join(TOP_KEYS)}")
    unknown = [k for k in data if k not in TOP_KEYS]
    if unknown:
        raise SpecError(f"{unknown[0]}: unknown top-level key; allowed: {', '.join(TOP_KEYS)}")
    if smoke:
        if "smoke" not in data:
            raise SpecError(f"smoke: {path} has no smoke form")
        data = _merge(data, _mapping(data["smoke"], "smoke"), "smoke.")
    if "out" not in data or not isinstance(data["out"], str) or not data["out"]:
        raise SpecError("out: required, the sweep's directory (relative to the spec file or absolute)")
    out = Path(data["out"])
    # absolute: trials may run elsewhere (Ray Tune runs each in a working directory of its own)
    out = Path(os.path.abspath(out if out.is_absolute() else path.parent / out))
    base = _mapping(data.get("base"), "base")
    grid = _mapping(data.get("grid"), "grid")
    known = {f.name for f in fields(Config)} | {"env", "variant", "total_steps"}
    for where, mapping in (("base", base), ("grid", grid)):
        for key in mapping:
            if key not in known:
                raise SpecError(f"{where}.{key}: not a Config field (nor env, variant, total_steps)")
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise SpecError(f"grid.{key}: must be a non-empty list of values")
    for key in [k for k in grid if k in base]:
        raise SpecError(f"grid.{key}: also set in base; set it in one place")
    runtime_map = _mapping(data.get("runtime"), "runtime")
    for key in runtime_map:
        if key not in RUNTIME_KEYS:
            raise SpecError(f"runtime.{key}: unknown; allowed: {', '.join(RUNTIME_KEYS)} (threads = resources.cpus)")
    resources = {"cpus": 1, "gpus": 0, **_mapping(data.get("resources"), "resources")}
    for key, value in resources.items():
        if key not in RESOURCE_KEYS:
            raise SpecError(f"resources.{key}: unknown; allowed: {', '.join(RESOURCE_KEYS)}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
            raise SpecError(f"resources.{key}: must be a non-negative number, got {value!r}")
    if resources["cpus"] < 1 or resources["cpus"] != int(resources["cpus"]):
        raise SpecError(f"resources.cpus: must be a whole number >= 1, got {resources['cpus']!r}")
    try:
        runtime = Runtime(**runtime_map, threads=int(resources["cpus"]))
    except (ConfigError, TypeError) as exc:
        raise SpecError(f"runtime: {exc}") from None
    studies: dict[str, dict[str, Any]] = {}
    raw_studies = data.get("studies") or {}
    if isinstance(raw_studies, list):
        raw_studies = {name: {} for name in raw_studies}
    for name, params in _mapping(raw_studies, "studies").items():
        if name not in STUDY_KEYS:
            raise SpecError(f"studies.{name}: unknown study; allowed: {', '.join(STUDY_KEYS)}")
        params = _mapping(params, f"studies.{name}")
        for key in params:
            if key not in STUDY_KEYS[name]:
                raise SpecError(f"studies.{name}.{key}: unknown setting; allowed: {', '.join(STUDY_KEYS[name])}")
        studies[name] = {**STUDY_KEYS[name], **params}
    retries = data.get("retries", 1)
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise SpecError(f"retries: must be a non-negative integer, got {retries!r}")
    snapshots = data.get("snapshots", False)
    if not isinstance(snapshots, bool):
        raise SpecError(f"snapshots: must be true or false, got {snapshots!r}")
    spec = Spec(path, out, base, grid, runtime, resources, studies, retries, smoke, snapshots)
    _check_studies(spec)
    spec.trials()  # every trial's Config must validate now, not hours into the sweep
    _check_envs(spec)
    return spec


COUNTS = {"episodes": 1, "seeds": 1, "steps": 1, "samples": 1, "restarts": 1, "sarsa_episodes": 1}
COUNTS |= {"sarsa_iterations": 1, "seed": 0, "spsa_samples": 1}
"""Study settings that are counts, with their least value (the same bounds as the commands' flags)."""


def _check_counts(name: str, params: dict[str, Any]) -> None:
    for key, least in COUNTS.items():
        value = params.get(key)
        if key not in params or (value is None and STUDY_KEYS[name].get(key, 0) is None):
            continue  # a count whose default is null may be null (spsa_samples: rs's samples)
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise SpecError(f"studies.{name}.{key}: must be an integer >= {least}, got {value!r}")


def _check_studies(spec: Spec) -> None:
    from qcsane.studies.paper.robustness import grid_cells

    for name, params in spec.studies.items():
        _check_counts(name, params)

    if "robustness" in spec.studies:
        p = spec.studies["robustness"]
        try:
            grid_cells([], [float(s) for s in p["sigmas"]], int(p["seeds"]), int(p["episodes"]))
        except (TypeError, ValueError) as exc:
            raise SpecError(f"studies.robustness: {exc}") from None
    if "attack" in spec.studies:
        from qcsane.errors import StudyError
        from qcsane.studies.attacks.methods import check_attack
        from qcsane.studies.attacks.protocol import resolve_eps, sarsa_scan, settings_of

        p = spec.studies["attack"]
        try:
            envs = {t.env for t in spec.trials()}
            for env in sorted(envs):  # 'standard' must have a value for every trial's environment
                check_attack(list(p["methods"]), resolve_eps(list(p["eps"]), env), int(p["episodes"]), settings_of(p))
            sarsa_scan(p)
        except (TypeError, ValueError, StudyError) as exc:
            raise SpecError(f"studies.attack: {exc}") from None
    if "shift" in spec.studies:
        p = spec.studies["shift"]
        for key in ("mass", "friction", "gain"):
            if not isinstance(p[key], list) or any(not isinstance(f, (int, float)) or f <= 0 for f in p[key]):
                raise SpecError(f"studies.shift.{key}: a list of positive factors, got {p[key]!r}")
        noise = p.get("action_noise", [])
        if not isinstance(noise, list) or any(not isinstance(f, (int, float)) or f < 0 for f in noise):
            raise SpecError(f"studies.shift.action_noise: a list of standard deviations >= 0, got {noise!r}")
    for name, p in spec.studies.items():
        if p.get("model") not in ("best", "last"):
            raise SpecError(f"studies.{name}.model: must be best or last, got {p.get('model')!r}")


def _check_envs(spec: Spec) -> None:
    """Each trial's environment resolves as ``gym.make`` resolves it (a ``module:Name-v0`` id imports its module)."""
    from qcsane.envs import make_env, registered_spec
    from qcsane.errors import EnvError

    for env in sorted({t.env for t in spec.trials()}):
        try:
            registered_spec(env)
            with warnings.catch_warnings():  # a deprecated id (the paper's Reacher-v4) says so when its trial runs
                warnings.simplefilter("ignore")
                make_env(env).close()  # its spaces: a discrete action space is refused now, not when its trial starts
        except EnvError as exc:
            raise SpecError(f"{'grid.env' if 'env' in spec.grid else 'base.env'}: {exc}") from None


def load_spec(path: str | Path, smoke: bool = False) -> Spec:
    """Read and validate the YAML spec at ``path`` (its smoke form with ``smoke``)."""
    return parse_spec(_read(Path(path), ()), path, smoke)


def _read(p: Path, seen: tuple[Path, ...]) -> Any:
    """The spec's mapping with its ``extends`` chain resolved (``out`` made relative to ``p``)."""
    if not p.exists():
        raise SpecError(f"sweep spec {p} does not exist" + (f" (extended by {seen[-1]})" if seen else ""))
    if p.resolve() in seen:
        raise SpecError(f"extends: {p} extends itself")
    try:
        with open(p) as fh:  # a stream, so that the error names the file, not "<unicode string>"
            data = yaml.safe_load(fh)
    except yaml.YAMLError as exc:
        raise SpecError(f"cannot parse {p}: {' '.join(str(exc).split())}") from None
    if not isinstance(data, dict) or "extends" not in data:
        return data
    parent_path = p.parent / str(data.pop("extends"))
    parent = _read(parent_path, (*seen, p.resolve()))
    if not isinstance(parent, dict):
        raise SpecError(f"extends: {parent_path} is not a sweep spec mapping")
    parent_smoke = _mapping(parent.pop("smoke", None), "smoke")
    for mapping in (parent, parent_smoke):  # the parent's paths are relative to the parent's file
        if isinstance(mapping.get("out"), str):
            mapping["out"] = os.path.relpath(os.path.normpath(parent_path.parent / mapping["out"]), p.parent)
    smoke = _merge(parent_smoke, _mapping(data.pop("smoke", None), "smoke"), "smoke.")
    merged = _merge(parent, data, "")
    if smoke:
        merged["smoke"] = smoke
    return merged
