"""Scale on one machine: 1, 4 and 16 vehicles against 1 and 4 RSUs through one router on
loopback, then 2 routers meshed (one region each) with every vehicle crossing from one to the other.

The RSUs replay a recording of the real RSU on the system benchmark's drive (benchmarks/drive.py:
recorded once by roadside_unit/record.py, then restamped and re-signed per message by
roadside_unit/replay.py at the drive's rate); the vehicles are vehicle_client/listener.py: the
real gate and decode of every message, no network. Each cell (benchmarks/scale.py) measures over
its window: delivered messages per second (over all vehicles), latency (the header's send time
to the vehicle's Zenoh callback, before its gate) p50/p99, loss (1 - delivered / what its
vehicles subscribed to), the routers' CPU (% of one core) and each RSU's uplink (its TCP
sockets' bytes sent), which must not grow with the number of vehicles: the router fans out,
not the RSU.

In the mesh, region A's RSUs are on router A, region B's on router B, half the vehicles on each
router; every vehicle is in region A for the first half of the window and in region B for the
second (a message sent while it crosses counts against the region it is in from halfway through
its overlap, vehicle_client/listener.py), so half of them receive over the mesh in each half.
An RSU whose region nobody is in sends nothing: Zenoh drops a sample at the publisher when no
subscriber matches, so region A's uplink stops in the second half.

    python -m benchmarks.bench_scale [--quick] [--duration-s 12] [--rate-hz R]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from benchmarks.common import record
from benchmarks.drive import SEQUENCE, make_drive
from benchmarks.faults import CHECKPOINT
from benchmarks.scale import Bench, RsuPlan, VehiclePlan, run_cell
from roadside_unit.config import RsuConfig
from roadside_unit.record import record as record_rsu
from shared.wire.recording import read_recording

CELLS = [(rsus, vehicles) for rsus in (1, 4) for vehicles in (1, 4, 16)]  # one router
MESH = [(2, 4), (2, 16)]  # RSUs per region, vehicles (half on each router)
QUICK_CELLS, QUICK_MESH = [(1, 2)], [(1, 2)]
REGION, REGION_A, REGION_B = "demo", "region-a", "region-b"


def one_router(bench: Bench, rsus: int, vehicles: int, duration_s: float, rate_hz: float) -> dict:
    plans = [RsuPlan(f"rsu{i}", REGION, 0) for i in range(rsus)]
    cars = [VehiclePlan((REGION,), 0) for _ in range(vehicles)]
    return run_cell(bench, f"r1-s{rsus}-v{vehicles}", plans, cars, duration_s, rate_hz)


def mesh(bench: Bench, per_region: int, vehicles: int, duration_s: float, rate_hz: float) -> dict:
    plans = [RsuPlan(f"rsu-a{i}", REGION_A, 0) for i in range(per_region)]
    plans += [RsuPlan(f"rsu-b{i}", REGION_B, 1) for i in range(per_region)]
    cars = [VehiclePlan((REGION_A, REGION_B), i % 2) for i in range(vehicles)]
    return run_cell(bench, f"r2-s{2 * per_region}-v{vehicles}", plans, cars, duration_s, rate_hz, cross=True)


def run(folder: Path, quick: bool, duration_s: float, rate_hz: float | None, frames: int) -> dict:
    """Every cell, its files under ``folder``; the result ``record`` writes."""
    started = time.time()
    bench = Bench(folder, folder / "rsu.rec")
    rows, mesh_rows = [], []
    try:
        # the routers boot while the drive is made and recorded; --quick needs the second one soon
        bench.start_routers(2 if quick else 1, wait=False)
        drive = make_drive(folder / "drive", frames=frames)
        record_rsu(RsuConfig(data=drive, checkpoint=CHECKPOINT, sequence=SEQUENCE), bench.recording)
        rec = read_recording(bench.recording)
        rate = rate_hz or rec.meta.rate_hz
        size = f"{rec.mean_bytes():.0f} B/message"
        print(f"recorded {len(rec.frames)} frames of {SEQUENCE}: {size}, {rate:g} Hz")
        print(HEAD)
        bench.wait_routers()
        for rsus, vehicles in QUICK_CELLS if quick else CELLS:
            rows.append(one_router(bench, rsus, vehicles, duration_s, rate))
            print(line(rows[-1]), flush=True)
        bench.start_routers(2)
        for per_region, vehicles in QUICK_MESH if quick else MESH:
            mesh_rows.append(mesh(bench, per_region, vehicles, duration_s, rate))
            print(line(mesh_rows[-1]), flush=True)
    finally:
        bench.close()
    return {
        "duration_s": duration_s,
        "rate_hz": rate,
        "message_bytes": round(rec.mean_bytes()),
        "recorded_frames": len(rec.frames),
        "rows": rows,
        "mesh": {"regions": [REGION_A, REGION_B], "rows": mesh_rows},
        "uplink_growth": uplink_growth(rows),
        "run_s": round(time.time() - started, 1),
    }


def uplink_growth(rows: list[dict]) -> dict[str, float]:
    """Per RSU count: each RSU's uplink bytes/s with the most vehicles over that with the fewest
    (1.0: the uplink does not grow with the vehicles)."""
    out = {}
    for rsus in sorted({r["rsus"] for r in rows}):
        cells = sorted((r for r in rows if r["rsus"] == rsus), key=lambda r: r["vehicles"])
        if len(cells) > 1:
            first, last = (sum(c["rsu_uplink_bytes_per_s"]) / rsus for c in (cells[0], cells[-1]))
            name = f"{rsus}_rsus_{cells[0]['vehicles']}_to_{cells[-1]['vehicles']}_vehicles"
            out[name] = round(last / first, 3)
    return out


HEAD = (
    f"{'routers':>7}{'RSUs':>5}{'veh':>5}{'msg/s':>8}{'p50 ms':>8}{'p99 ms':>8}{'loss':>8}"
    f"{'router CPU %':>14}{'uplink B/s per RSU':>30}{'+B/msg':>8}{'mesh':>6}"
)


def line(row: dict) -> str:
    cpu = "/".join(f"{c:.1f}" for c in row["router_cpu_pct"])
    uplink = " ".join(f"{u:,}" for u in row["rsu_uplink_bytes_per_s"])
    lat = row["latency_ms"]
    return (
        f"{row['routers']:>7}{row['rsus']:>5}{row['vehicles']:>5}{row['delivered_per_s']:>8.1f}"
        f"{lat['p50'] or 0:>8.2f}{lat['p99'] or 0:>8.2f}{row['loss'] or 0:>8.4f}{cpu:>14}"
        f"{uplink:>30}{framing(row):>8}{row['delivered_across_mesh']:>6}"
    )


def framing(row: dict) -> str:
    """What the RSUs' sockets sent beyond the messages they published, per message: Zenoh's
    framing, the same for any number of vehicles unless an RSU sent a copy per vehicle. A mesh
    cell has none to show: its RSUs publish to no one while their region is empty, and Zenoh
    then sends nothing."""
    extra = sum(row["rsu_uplink_bytes"]) - sum(row["rsu_published_bytes"])
    return f"{extra / row['published']:.1f}" if row["routers"] == 1 and row["published"] else "-"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="two small cells of a few seconds (not recorded)")
    p.add_argument("--duration-s", type=float, help="each cell's window (default 12, --quick 3)")
    p.add_argument("--rate-hz", type=float, help="each RSU's rate (default: the drive's, as the real RSU)")
    p.add_argument("--frames", type=int, help="frames recorded (default 16, --quick 1)")
    p.add_argument("--keep", type=Path, help="leave the logs and files here (default: a temporary folder)")
    args = p.parse_args()
    duration_s = args.duration_s or (3.0 if args.quick else 12.0)
    frames = args.frames or (1 if args.quick else 16)
    if duration_s <= 0 or frames < 1 or (args.rate_hz is not None and not 0 < args.rate_hz <= 100):
        p.error("--duration-s must be > 0, --frames >= 1 and --rate-hz in (0, 100]")
    if args.keep is not None and args.keep.exists() and any(args.keep.iterdir()):
        p.error(f"--keep {args.keep}: the folder is not empty")
    with tempfile.TemporaryDirectory(prefix="bench_scale-") as tmp:
        folder = args.keep or Path(tmp)
        result = run(folder, args.quick, duration_s, args.rate_hz, frames)
    print(f"uplink per RSU, most vehicles / fewest: {result['uplink_growth']}; {result['run_s']} s in all")
    if args.quick:
        print("quick run: not recorded")
        return
    print(f"recorded to {record('scale', result)}")


if __name__ == "__main__":
    main()
