"""``v2i export CKPT --out DIR``: a checkpoint's graphs for onnxruntime, TensorRT and the like."""

from __future__ import annotations

import argparse
from pathlib import Path

from shared.io import fail
from shared.pipeline.config import PROFILE_NAMES


def cmd_export(args: argparse.Namespace) -> int:
    from shared.checkpoint import CheckpointError
    from shared.export.onnx_graphs import export_checkpoint  # torch and onnx: not for `v2i --help`

    try:
        manifest = export_checkpoint(args.checkpoint, args.out, args.profile)
    except (CheckpointError, ValueError, OSError) as exc:
        return fail(str(exc).splitlines()[0])
    for graph in manifest["graphs"].values():
        shapes = ", ".join(f"{i['name']} {i['shape']}" for i in graph["inputs"])
        print(f"{args.out / graph['file']} ({graph['runs_on']}): {shapes}")
    print(f"wrote {args.out / 'manifest.json'} (opset {manifest['opset']}; outside ONNX: "
          f"{', '.join(manifest['outside_onnx'])})")
    return 0


def add_export_parser(sub: argparse._SubParsersAction) -> None:
    ex = sub.add_parser("export", help="write a checkpoint's RSU and vehicle halves and heads as ONNX graphs")
    ex.add_argument("checkpoint", type=Path)
    ex.add_argument("--out", type=Path, required=True, help="folder for the .onnx files and manifest.json")
    ex.add_argument("--profile", choices=PROFILE_NAMES, default="default", help="whose heads to export")
    ex.set_defaults(func=cmd_export)
