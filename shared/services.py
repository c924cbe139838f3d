"""`v2i router`, `v2i rsu`, `v2i vehicle`: the processes of a deployment, one per command."""

from __future__ import annotations

import argparse
import json
import signal
import threading
from pathlib import Path

from pydantic import BaseModel, ValidationError

from shared.data.format import DatasetError
from shared.io import fail, folder_problem, validation_message
from shared.model.config import PRECISION_NAMES
from shared.pipeline.config import PROFILE_NAMES
from shared.transport.link import PROFILES
from shared.wire import DEFAULT_CODEC, CodecSpec


def cmd_router(args: argparse.Namespace) -> int:
    """A zenoh-python session in router mode (there is no zenohd on PyPI); runs until signalled."""
    from shared.transport.session import TransportConfigError, open_session

    try:
        session = open_session(args.config, mode="router", listen=args.listen, connect=args.connect)
    except TransportConfigError as exc:
        return fail(str(exc))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(f"router up, listening on {args.listen or 'the config endpoints'}", flush=True)
    stop.wait()
    session.close()
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """The vehicle's report rebuilt from its frames.jsonl (a vehicle killed before writing one)."""
    from shared.data.format import DatasetError
    from shared.data.viz import SHOW_SCORE
    from shared.io import write_json_atomic
    from shared.metrics.report import format_report
    from vehicle_client.outputs import rebuild_report

    out = args.out or args.frames.with_name("report.rebuilt.json")
    map_path = out.with_name("map.rebuilt.geojson")
    try:
        report = rebuild_report(args.frames, args.data, map_path, SHOW_SCORE)
    except (ValueError, OSError, DatasetError) as exc:
        return fail(str(exc).splitlines()[0])
    write_json_atomic(out, report, indent=2)
    print(format_report(report))
    print(f"report written to {out}, its map to {map_path}")
    return 0


def config_from(schema: type[BaseModel], args: argparse.Namespace, **extra: object) -> BaseModel:
    """The process config from the command line: every option named like a config field."""
    values = {k: getattr(args, k) for k in schema.model_fields if getattr(args, k, None) is not None}
    return schema(**values, **extra)


def options(*schemas: type[BaseModel], **renamed: str) -> dict[str, str]:
    """Config field -> the command-line option that sets it (``--kebab-case``, unless renamed)."""
    names = {name: "--" + name.replace("_", "-") for schema in schemas for name in schema.model_fields}
    return {**names, **renamed}


def codec_from(args: argparse.Namespace) -> CodecSpec:
    """The RSU's wire codec from its command line (``launch.codec_options`` writes these). Without
    --delta, a dense int8 tensor is sent as the default codec sends it, any other without."""
    delta = args.delta
    if delta is None:
        delta = DEFAULT_CODEC.delta if args.quant == "int8" and args.sparse is None else "none"
    return CodecSpec(
        quant=args.quant,
        sparse_threshold=args.sparse,
        delta=delta,
        compression=args.compression,
        level=args.level,
    )


def cmd_rsu(args: argparse.Namespace) -> int:
    from roadside_unit.config import RsuConfig
    from roadside_unit.service import run_rsu
    from shared.checkpoint import CheckpointError

    try:
        config = config_from(RsuConfig, args, codec=codec_from(args))
    except ValidationError as exc:
        return fail(
            validation_message(exc, "v2i rsu", options(RsuConfig, CodecSpec, sparse_threshold="--sparse"))
        )
    try:
        run_rsu(config)
    except ValidationError as exc:  # a header built from the data (an RSU id, a grid) it rejects
        return fail(validation_message(exc, "v2i rsu"))
    except (ValueError, OSError, CheckpointError, DatasetError) as exc:
        return fail(str(exc).splitlines()[0])
    return 0


def vehicle_config(args: argparse.Namespace) -> BaseModel:
    """The VehicleConfig of a ``v2i vehicle`` command line (raises ValidationError on bad values)."""
    from vehicle_client.config import VehicleConfig

    return config_from(VehicleConfig, args, use_rsu=not args.no_rsu, link_stamps=not args.ignore_link_stamps)


def cmd_vehicle(args: argparse.Namespace) -> int:
    from shared.checkpoint import CheckpointError
    from vehicle_client.config import VehicleConfig
    from vehicle_client.service import run_vehicle

    try:
        config = vehicle_config(args)
    except ValidationError as exc:
        names = options(VehicleConfig, use_rsu="--no-rsu", link_stamps="--ignore-link-stamps")
        return fail(validation_message(exc, "v2i vehicle", names))
    # before the model loads and the drive runs: the outputs must have somewhere to go
    outputs = [("--out", config.out)] + ([("--report", config.report.parent)] if config.report else [])
    for option, folder in outputs:
        problem = folder_problem(folder)
        if problem:
            return fail(f"v2i vehicle: {option}: cannot write {folder} ({problem})")
    try:
        report = run_vehicle(config)
    except ValidationError as exc:  # a header built from the data (an RSU id, a grid) it rejects
        return fail(validation_message(exc, "v2i vehicle"))
    except (ValueError, OSError, CheckpointError, DatasetError) as exc:
        return fail(str(exc).splitlines()[0])
    if args.print_json:
        print(json.dumps(report))
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="dataset folder to replay")
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--sequence", help="drive to replay (default: the first drive of the val split)")
    p.add_argument("--region", default="demo")
    p.add_argument(
        "--zenoh-config",
        type=Path,
        help="json5 session config (default deploy/zenoh/rsu.json5 or vehicle.json5: a client of the router)",
    )
    p.add_argument("--connect", nargs="+", help="router endpoints, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--speed", type=float, default=1.0, help="1 = recorded rate, 0 = as fast as possible")
    p.add_argument(
        "--start-wall-us",
        type=int,
        help="shared replay start, wall-clock µs (v2i launch sets it; by hand, give the RSU and the "
        "vehicle the same time a few seconds ahead, or they replay out of step)",
    )
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--precision", choices=PRECISION_NAMES, help="bf16: convolutions under bf16 autocast")
    p.add_argument(
        "--runtime", choices=["torch", "onnx"], help="onnx: the --onnx export on onnxruntime (default torch)"
    )
    p.add_argument("--onnx", type=Path, help="the checkpoint's export folder (v2i export CKPT --out DIR)")


def add_service_parsers(sub: argparse._SubParsersAction) -> None:
    router = sub.add_parser("router", help="run a Zenoh router (a zenoh-python session in router mode)")
    router.add_argument("--config", type=Path, help="json5 config (default deploy/zenoh/router.json5 values)")
    router.add_argument("--listen", nargs="+", help="endpoints, e.g. tcp/127.0.0.1:7447")
    router.add_argument(
        "--connect", nargs="+", help="other routers to mesh with, e.g. tcp/127.0.0.1:7448 (default: none)"
    )
    router.set_defaults(func=cmd_router)

    rsu = sub.add_parser("rsu", help="roadside unit: replay RSU cameras, encode BEV, publish")
    _common(rsu)
    rsu.add_argument("--rsu-id")
    codec = DEFAULT_CODEC  # the options' defaults are the default codec's
    rsu.add_argument("--quant", choices=["fp32", "fp16", "int8"], default=codec.quant)
    rsu.add_argument("--sparse", type=float, help="send only cells with confidence >= this (0-1)")
    rsu.add_argument(
        "--delta",
        choices=["none", "rows+cols"],
        help=f"int8 values as differences to their neighbours (default: {codec.delta} for dense int8)",
    )
    rsu.add_argument("--compression", choices=["none", "zstd", "lz4"], default=codec.compression)
    rsu.add_argument("--level", type=int, default=codec.level, help="compression level (zstd 1-22, lz4 0-16)")
    rsu.add_argument("--link", default="ideal", help=f"link profile: {', '.join(PROFILES)}")
    rsu.add_argument("--link-loss", type=float, metavar="P", help="per-fragment loss, not the profile's")
    rsu.add_argument(
        "--blackout",
        type=float,
        nargs=2,
        metavar=("START_S", "DURATION_S"),
        help="the link carries nothing for DURATION_S seconds from START_S seconds into the drive",
    )
    rsu.add_argument("--stats", type=Path, help="write stage timings here at exit")
    rsu.add_argument(
        "--heartbeat-s",
        type=float,
        metavar="S",
        help="seconds between status heartbeats, sent whether or not frames flow (default 1)",
    )
    rsu.add_argument(
        "--tile-every-s",
        type=float,
        metavar="S",
        help="seconds between ground tiles, the cameras' view of the road the vehicle's refiner reads, "
        "sent through the same link (default 1; 0: none)",
    )
    rsu.add_argument(
        "--tile-m",
        type=float,
        metavar="M",
        help="the tile's cells in metres (default: what the checkpoint's refiners read; none if none)",
    )
    rsu.add_argument("--key", type=Path, help="PEM private key that signs every message (v2i keys generate)")
    rsu.set_defaults(func=cmd_rsu)

    veh = sub.add_parser(
        "vehicle", help="vehicle: replay the front camera, fuse RSU features, decode the map"
    )
    _common(veh)
    veh.add_argument("--sync", choices=["sync", "async"], default="sync")
    veh.add_argument("--deadline-ms", type=float, default=300.0)
    veh.add_argument("--staleness-ms", type=float, default=600.0)
    veh.add_argument(
        "--tile-max-age-s",
        type=float,
        metavar="S",
        help="read RSU ground tiles up to this old, where the refiner reads them (default 10)",
    )
    veh.add_argument("--no-rsu", action="store_true", help="vehicle-only")
    veh.add_argument(
        "--profile",
        choices=PROFILE_NAMES,
        help="the stages after the network: the checkpoint's 'default' (fast) or opt-in 'full' profile",
    )
    veh.add_argument(
        "--ignore-link-stamps",
        action="store_true",
        help="hand RSU messages on when Zenoh delivers them, not at their emulated-link arrival stamp",
    )
    veh.add_argument("--trust-store", type=Path, help="the RSU keys it trusts: it fuses only what they sign")
    veh.add_argument(
        "--allow-unsigned", action="store_true", help="a testbed without keys: fuse unsigned messages too"
    )
    veh.add_argument(
        "--future-ms", type=float, metavar="MS", help="refuse RSU messages stamped more than this ahead (40)"
    )
    veh.add_argument(
        "--max-age-ms", type=float, metavar="MS", help="refuse RSU messages older than this on arrival (2000)"
    )
    veh.add_argument("--out", type=Path, default=Path("vehicle_out"))
    veh.add_argument("--report", type=Path, help="report JSON (default OUT/report.json)")
    veh.add_argument("--print-json", action="store_true")
    veh.set_defaults(func=cmd_vehicle)

    report = sub.add_parser("report", help="rebuild a vehicle's report from its frames.jsonl (after a crash)")
    report.add_argument("frames", type=Path, help="the vehicle's OUT/frames.jsonl")
    report.add_argument("--data", type=Path, required=True, help="the dataset it replayed (the GT)")
    report.add_argument(
        "--out", type=Path, help="default: report.rebuilt.json beside FRAMES (and map.rebuilt.geojson)"
    )
    report.set_defaults(func=cmd_report)
