"""The running system per link profile and codec: bytes/frame, Mbps, FPS (compute and end to end),
latency and online mAP, measured by real RSU and vehicle processes over Zenoh on loopback.

Each row is one `launch` of a router, one RSU and one V&I vehicle (sync mode) on the same drive.
The measured link stage (RSU hand-over -> the vehicle's application receives it) is checked
against its physical limit: bytes / bandwidth + latency + mean jitter (goal: within 10%).
The real loopback Zenoh hop runs inside the emulated latency (shared/transport/link_arrival.py),
so that check covers the radio model and the vehicle's hold timing, and the hop only where it
outlasts the latency; the hop itself (publish -> Zenoh delivery) is recorded beside it.
A vehicle-only run on the same drive gives the baseline mAP.

    python -m benchmarks.bench_system --checkpoint checkpoints/tiny-vi.pt [--frames 16]
"""

from __future__ import annotations

import argparse
import socket
import tempfile
from pathlib import Path

from benchmarks.common import record
from benchmarks.drive import SEQUENCE, make_drive
from shared.launch import RsuSpec, Scenario, VehicleSpec, launch
from shared.transport.link import get_profile
from shared.wire import DEFAULT_CODEC, CodecSpec

PROFILES = ["ideal", "dsrc-6mbps", "dsrc-27mbps", "cv2x", "lte", "5g"]
CODECS = {
    "default (int8+delta+zstd6)": DEFAULT_CODEC,
    "fp16+zstd": CodecSpec(quant="fp16", compression="zstd"),
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def row(profile: str, codec: str, report: dict) -> dict:
    link = report["latency_ms"]["stages"].get("link", {})
    emulation = report.get("link_emulation", {})
    prof = get_profile(profile)
    nbytes = report["bandwidth"]["bytes_per_message"]
    serialization_ms = nbytes * 8 / (prof.bandwidth_mbps * 1e6) * 1e3 if prof.bandwidth_mbps else 0.0
    # plus the configured latency and the median of the half-normal jitter, sigma * 0.674, as the
    # delay it is compared with is a median (files before 2026-12-17 added the mean, 0.798 sigma)
    limit_ms = serialization_ms + prof.latency_ms + 0.674 * prof.jitter_ms
    return {
        "profile": profile,
        "codec": codec,
        "frames": report["frames"],
        "frames_with_rsu": report["frames_with_rsu"],
        "bytes_per_message": nbytes,
        "mbps": report["bandwidth"]["mbps"],
        "fps_compute": report["fps"]["compute"],
        "fps_end_to_end": report["fps"]["end_to_end"],
        "latency_p50_ms": report["latency_ms"]["p50"],
        "latency_p99_ms": report["latency_ms"]["p99"],
        "link_p50_ms": link.get("p50"),
        # the same fused messages' link stage taken apart: what the radio model asked for (its own
        # jitter draws), the real Zenoh hop (publish -> delivery) and the hold in between
        "link_model_p50_ms": emulation.get("model_ms", {}).get("p50"),
        "transport_p50_ms": emulation.get("transport_ms", {}).get("p50"),
        "transport_p99_ms": emulation.get("transport_ms", {}).get("p99"),
        "link_hold_p50_ms": emulation.get("hold_ms", {}).get("p50"),
        "overdue": emulation.get("overdue"),
        "link_physical_limit_ms": round(limit_ms, 2),
        "link_over_limit_pct": round(100 * (link["p50"] - limit_ms) / limit_ms, 1)
        if link and limit_ms > 0
        else None,
        "received": report["rsu_messages"]["received"],
        "used": report["rsu_messages"]["used"],
        "mAP": round(report["accuracy"]["mAP"], 2),
        # the RSU ground tiles the refiners read (None: the checkpoint's refiners read none)
        "tiles": report.get("tiles"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("checkpoints/tiny-vi.pt"))
    parser.add_argument("--vehicle-checkpoint", type=Path, default=Path("checkpoints/tiny-v.pt"))
    parser.add_argument("--frames", type=int, default=16, help="frames in the replayed drive")
    parser.add_argument("--profiles", nargs="+", default=PROFILES)
    parser.add_argument("--codecs", nargs="+", choices=list(CODECS), default=list(CODECS))
    parser.add_argument(
        "--tile-every-s",
        type=float,
        default=1.0,
        metavar="S",
        help="the RSU's ground tile every S seconds, where the checkpoint's refiners read one (0: none)",
    )
    parser.add_argument("--record", default="system", help="results/<name>.json")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data = make_drive(Path(tmp) / "data", args.frames)
        alone = Scenario(
            name="vehicle-only",
            data=data,
            checkpoint=args.vehicle_checkpoint,
            port=free_port(),
            start_delay_s=10,
            vehicles=[VehicleSpec(sequence=SEQUENCE, use_rsu=False)],
        )
        baseline = launch(alone, Path(tmp) / alone.name)["vehicles"][0]
        if "error" not in baseline:
            print(f"vehicle-only ({args.vehicle_checkpoint}): mAP {baseline['accuracy']['mAP']:.1f}")
        for profile in args.profiles:
            for name in args.codecs:
                spec = CODECS[name]
                sc = Scenario(
                    name=f"{profile}-{name}",
                    data=data,
                    checkpoint=args.checkpoint,
                    port=free_port(),
                    start_delay_s=10,
                    rsus=[
                        RsuSpec(sequence=SEQUENCE, link=profile, codec=spec, tile_every_s=args.tile_every_s)
                    ],
                    vehicles=[VehicleSpec(sequence=SEQUENCE, sync="sync", deadline_ms=400)],
                )
                summary = launch(sc, Path(tmp) / sc.name)
                report = summary["vehicles"][0]
                if "error" in report:
                    print(f"{sc.name}: {report['error']}")
                    continue
                r = row(profile, name, report)
                rows.append(r)
                print(
                    f"{profile:<12}{name:<22}{r['bytes_per_message'] / 1e3:7.1f} KB {r['mbps']:7.3f} Mbps "
                    f"FPS {r['fps_compute']:5.1f}/{r['fps_end_to_end']:5.1f}  lat {r['latency_p50_ms']:6.0f}/"
                    f"{r['latency_p99_ms']:6.0f} ms  link {r['link_p50_ms']} "
                    f"(limit {r['link_physical_limit_ms']}, model {r['link_model_p50_ms']}, "
                    f"hop {r['transport_p50_ms']})"
                    f"  used {r['used']}/{r['frames']}  mAP {r['mAP']:.1f}"
                )
    vehicle_only = None if "error" in baseline else round(baseline["accuracy"]["mAP"], 2)
    path = record(
        args.record,
        {
            "checkpoint": str(args.checkpoint),
            "frames": args.frames,
            "tile_every_s": args.tile_every_s,
            "vehicle_only": {"checkpoint": str(args.vehicle_checkpoint), "mAP": vehicle_only},
            "rows": rows,
        },
    )
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
