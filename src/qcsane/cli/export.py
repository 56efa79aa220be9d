"""``qcsane export``: the acting path as ONNX (for onnxruntime) or the spiking layers as NIR (neuromorphic)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from qcsane.cli.common import CLIError, add_untrained_flag, check_trained


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="export an agent: the whole acting path as ONNX, or the spiking layers as NIR",
        description="onnx: raw observation -> action in one graph (normaliser, clipping, spike_ts steps "
        "unrolled), input 'obs' [batch, obs_dim] float32, output 'action'. nir: the spiking layers and the "
        "decoder as Affine + CubaLIF nodes; the normaliser, the receptive fields and the encoder stay on the "
        "host (the host file beside it, docs/deploy.md). --verify compares an independent consumer with the "
        "model on observations recorded from real episodes.",
    )
    p.add_argument("target", help="run directory (its model_best.pt) or model file")
    p.add_argument("--format", required=True, choices=["onnx", "nir"], help="onnx or nir")
    p.add_argument(
        "--out",
        required=True,
        help="file to write (e.g. policy.onnx, actor.nir); an existing folder or one ending in / gets "
        "policy.onnx or actor.nir inside it",
    )
    p.add_argument("--agent", type=int, help="which agent (default: the selected one)")
    p.add_argument("--verify", action="store_true", help="check the file with onnxruntime or snnTorch's NIR import")
    p.add_argument("--episodes", type=int, default=2, help="episodes recorded for --verify (default 2)")
    p.add_argument(
        "--quantize",
        choices=["int8", "int4"],
        help="round the acting path's weights and biases to a signed integer grid per layer first "
        "(qcsane.deploy.quantize); the files hold the quantised values and their scales",
    )
    p.add_argument(
        "--bias",
        choices=["affine", "neuron"],
        default="affine",
        help="nir: each layer's bias in its Affine node (default), or as weights from always-on neurons with every "
        "Affine bias zero (for importers that refuse biases, e.g. NIR's Lava example); docs/deploy.md",
    )
    p.add_argument("--json", action="store_true", help="print the verification as one JSON object")
    add_untrained_flag(p)
    p.set_defaults(func=cmd_export)


DEFAULT_NAMES = {"onnx": "policy.onnx", "nir": "actor.nir"}


def export_path(out: str, fmt: str) -> Path:
    """The file ``--out`` names: inside it when it is a folder (existing, or written with a trailing /)."""
    path = Path(out)
    if path.is_dir() or out.endswith(("/", "\\")):
        path.mkdir(parents=True, exist_ok=True)
        return path / DEFAULT_NAMES[fmt]
    if not path.parent.is_dir():
        raise CLIError(f"--out {out}: its folder {path.parent} does not exist")
    return path


def cmd_export(args: argparse.Namespace) -> int:
    from qcsane.deploy import require
    from qcsane.model import Model
    from qcsane.rundir.zoo import resolve_model

    if args.episodes < 1:
        raise CLIError("--episodes must be at least 1")
    if args.bias != "affine" and args.format != "nir":
        raise CLIError("--bias neuron is for --format nir (the ONNX graph computes in float on the host)")
    out = export_path(args.out, args.format)
    model_path, _ = resolve_model(args.target)
    model = Model.load(model_path, device="cpu")
    check_trained(model, model_path, args.allow_untrained)
    if args.quantize:
        from qcsane.deploy.quantize import quantize_actor

        quantize_actor(model, args.quantize)
    member = model.selected if args.agent is None else args.agent
    if args.format == "onnx":
        require("onnx")
        from qcsane.deploy.onnx_export import export_onnx, verify_onnx

        path = export_onnx(model, out, member)
    else:
        require("nir")
        from qcsane.deploy.nir_export import export_nir, verify_nir

        path = export_nir(model, out, member, args.bias)
    if not args.verify:
        print(f"wrote {path} (agent {member} of {model_path})")
        return 0
    from qcsane.deploy.energy import record_observations

    raw = args.format == "onnx"
    obs, _ = record_observations(model, model.env_id, member, args.episodes, 0, raw=raw)
    if raw:
        require("onnxruntime")
        result = verify_onnx(model, path, obs, member)
    else:
        require("snntorch")
        require("nirtorch")
        result = verify_nir(model, path, obs, member)
    result.update(file=str(Path(path)), agent=member, format=args.format)
    if args.json:
        print(json.dumps(result))
    else:
        print(f"wrote {path}; verified with {result['consumer']} on {result['observations']} recorded observations:")
        for key, value in result.items():
            if key not in ("consumer", "observations", "file", "agent", "format"):
                print(f"  {key}: {value}")
    return 0
