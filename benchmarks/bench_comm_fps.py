"""Communication-aware FPS as a deployment sees it: the vehicle's compute and end-to-end FPS,
latency by stage, bytes, RSU messages used and stale, and mAP, for every link profile in sync and
async mode, next to the same drive vehicle-only.

The RSU and the vehicle each get a core of their own (pinned, one torch thread each; the router
shares the RSU's core), so that neither steals the other's compute, as on separate boxes. The
drive is a 10 Hz pass through an unseen intersection, replayed slower than real time so that the
vehicle's single core keeps up with its camera (a vehicle that falls behind would measure its
queue, not the link); the replay speed and the frame interval it gives are recorded.

    python -m benchmarks.bench_comm_fps [--frames 100] [--speed 0.3] [--profiles ...] [--modes ...]

Records benchmarks/results/comm_fps.json. The goal: in async mode, end-to-end FPS / compute FPS
>= 0.95 on every profile.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from benchmarks.common import record
from benchmarks.drive import make_pass
from benchmarks.faults import free_port
from shared.launch import RsuSpec, Scenario, VehicleSpec, launch
from shared.transport.link import PROFILES

GOAL = 0.95
RSU_CORES, VEHICLE_CORES = [0], [1]


def row(profile: str, mode: str, report: dict) -> dict:
    """One comm_fps.json row from a vehicle's report."""
    fps = report["fps"]
    msgs = report["rsu_messages"]
    stages = report["latency_ms"]["stages"]
    return {
        "profile": profile,
        "sync": mode == "sync",
        "mode": mode,
        "frames": report["frames"],
        "fps_compute": fps["compute"],
        "fps_end_to_end": fps["end_to_end"],
        "ratio": round(fps["end_to_end"] / fps["compute"], 3) if fps["compute"] else None,
        # capture (the RSU's cameras for a fused frame, the ego camera otherwise) to map
        "latency_ms": {"p50": report["latency_ms"]["p50"], "p99": report["latency_ms"]["p99"]},
        # the fused frames' latency taken apart: the RSU's stages, the link, the vehicle's
        "stages_ms": {k: {"p50": v["p50"], "p99": v["p99"]} for k, v in stages.items()},
        "bytes_per_message": report["bandwidth"]["bytes_per_message"],
        "received": msgs["received"],
        "used": msgs["used"],
        "stale": msgs["stale"],
        "frames_with_rsu": report["frames_with_rsu"],
        "mAP": round(report["accuracy"]["mAP"], 2),
    }


def drive(sc: Scenario, folder: Path) -> dict:
    """One launch; its only vehicle's report, or a RuntimeError with the vehicle's error."""
    report = launch(sc, folder / sc.name, quiet=True)["vehicles"][0]
    if "error" in report:
        raise RuntimeError(f"{sc.name}: {report['error']}")
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("checkpoints/tiny-vi.pt"))
    parser.add_argument("--vehicle-checkpoint", type=Path, default=Path("checkpoints/tiny-v.pt"))
    parser.add_argument("--frames", type=int, default=100, help="frames of the 10 Hz drive")
    parser.add_argument("--speed", type=float, default=0.3, help="replay speed (0.3: a frame every 333 ms)")
    parser.add_argument("--profiles", nargs="+", default=list(PROFILES), choices=list(PROFILES))
    parser.add_argument("--modes", nargs="+", default=["async", "sync"], choices=["async", "sync"])
    parser.add_argument("--record", default="comm_fps", help="results/<name>.json")
    args = parser.parse_args()
    if len(os.sched_getaffinity(0)) < 2:
        raise SystemExit("error: bench_comm_fps pins the RSU and the vehicle to a core each: needs 2 cores")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data, sequence = make_pass(Path(tmp) / "data", args.frames, stride=1)
        common = {"data": data, "speed": args.speed, "start_delay_s": 12, "router_cpus": RSU_CORES}
        vehicle = {"sequence": sequence, "threads": 1, "cpus": VEHICLE_CORES}
        alone = drive(
            Scenario(
                name="vehicle-only",
                checkpoint=args.vehicle_checkpoint,
                port=free_port(),
                vehicles=[VehicleSpec(**vehicle, use_rsu=False)],
                **common,
            ),
            Path(tmp),
        )
        vehicle_only = {"fps_compute": alone["fps"]["compute"], "mAP": round(alone["accuracy"]["mAP"], 2)}
        vehicle_only["fps_end_to_end"] = alone["fps"]["end_to_end"]
        print(f"vehicle-only ({args.vehicle_checkpoint}): {vehicle_only}", flush=True)
        for profile in args.profiles:
            for mode in args.modes:
                sc = Scenario(
                    name=f"{profile}-{mode}",
                    checkpoint=args.checkpoint,
                    port=free_port(),
                    rsus=[RsuSpec(sequence=sequence, link=profile, threads=1, cpus=RSU_CORES)],
                    vehicles=[VehicleSpec(**vehicle, sync=mode, deadline_ms=300)],
                    **common,
                )
                r = row(profile, mode, drive(sc, Path(tmp)))
                rows.append(r)
                print(
                    f"{profile:<16}{mode:<6} FPS {r['fps_compute']:5.2f} / {r['fps_end_to_end']:5.2f} "
                    f"(x{r['ratio']}) latency {r['latency_ms']['p50']:.0f} / {r['latency_ms']['p99']:.0f} ms "
                    f"{r['bytes_per_message'] / 1e3:5.1f} KB  used {r['used']} stale {r['stale']}  "
                    f"mAP {r['mAP']:.2f}",
                    flush=True,
                )
    met = {mode: all(r["ratio"] >= GOAL for r in rows if r["mode"] == mode) for mode in args.modes}
    path = record(
        args.record,
        {
            "frames": args.frames,
            "drive_hz": 10,
            "speed": args.speed,
            "frame_interval_ms": round(100 / args.speed, 1),
            "pinning": {"rsu_and_router": RSU_CORES, "vehicle": VEHICLE_CORES, "torch_threads": 1},
            "checkpoint": str(args.checkpoint),
            "goal": {"async_ratio": GOAL, "met": met.get("async")},
            "rows": rows,
            "vehicle_only": {"checkpoint": str(args.vehicle_checkpoint), **vehicle_only},
        },
    )
    print(f"async end-to-end / compute >= {GOAL} on every profile: {met.get('async')}; recorded {path}")


if __name__ == "__main__":
    main()
