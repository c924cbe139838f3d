"""Trust and faults: the attacks a vehicle turns away, the faults it survives, and what each costs.

- Attacks under flood: a drive with the attacker of benchmarks/attacks.py putting 100 messages a
  second on the real RSU's key and 100 of a made-up RSU, side by side with clean drives (rounds
  alternate): the vehicle's FPS, its rejections by reason, and whether its map is the clean one.
  In a clean drive the attacker puts the same flood in another region, so that the work it and
  the router do on these 2 shared cores is in both, and the ratio is what the vehicle pays for
  receiving and refusing it.
- Faults (benchmarks/faults.py): an RSU and the router killed and restarted, the vehicle killed
  (its report rebuilt), a 5 s blackout and 0/10/30/50% fragment loss, each beside a
  vehicle-only run of the same drive.

    python -m benchmarks.bench_trust [--rounds 2]   # about 10 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

from benchmarks.attacks import Attacker
from benchmarks.common import record
from benchmarks.drive import SEQUENCE
from benchmarks.drive import make_drive as make_flood_drive
from benchmarks.faults import (
    CHECKPOINT,
    free_port,
    lossy_link,
    make_drive,
    router_restart,
    rsu_restart,
    vehicle_kill,
)
from shared.data.loader import V2IDataset
from shared.launch import RsuSpec, Scenario, VehicleSpec, launch, rsu_ids

FLOOD_HZ = 100.0
LOSSES = (0.0, 0.1, 0.3, 0.5)


def drive_once(data: Path, folder: Path, flood: bool) -> dict:
    """One signed sync drive (router, RSU, vehicle), flooded or with the flood elsewhere: its FPS,
    rejections, maps."""
    port = free_port()
    scenario = Scenario(
        name="flood" if flood else "clean",
        data=data,
        checkpoint=CHECKPOINT,
        port=port,
        start_delay_s=12,
        timeout_s=150,
        rsus=[RsuSpec(sequence=SEQUENCE)],
        vehicles=[VehicleSpec(sequence=SEQUENCE, sync="sync", deadline_ms=400)],
    )
    real = rsu_ids(V2IDataset(data), [SEQUENCE])[SEQUENCE]
    target = "demo" if flood else "elsewhere"
    with Attacker(f"tcp/127.0.0.1:{port}", real, str(CHECKPOINT), FLOOD_HZ, target) as attacker:
        summary = launch(scenario, folder)
    report = summary["vehicles"][0]
    lines = [json.loads(line) for line in (folder / "vehicle0" / "frames.jsonl").read_text().splitlines()]
    return {
        "fps_compute": report["fps"]["compute"],
        "fps_end_to_end": report["fps"]["end_to_end"],
        "mAP": round(report["accuracy"]["mAP"], 2),
        "fused": [(f["rsu"] or {}).get("seq") for f in lines],
        "maps": [f["vectors"] for f in lines],
        "rejected": report["rsu_messages"]["rejected"],
        "meta_rejected": report["rsu_meta"]["rejected"],
        "sent": attacker.sent,
    }


def flood_rounds(tmp: Path, rounds: int) -> dict:
    data = make_flood_drive(tmp / "flood_data")
    runs: dict[str, list[dict]] = {"clean": [], "flood": []}
    for i in range(rounds):
        for flood in (False, True):
            name = "flood" if flood else "clean"
            runs[name].append(drive_once(data, tmp / f"{name}{i}", flood))
            r = runs[name][-1]
            print(
                f"round {i} {name:<6} FPS {r['fps_compute']:.2f}/{r['fps_end_to_end']:.2f}  "
                f"rejected {r['rejected']}"
            )
    clean, flooded = runs["clean"][0], runs["flood"]
    median = {
        name: {m: statistics.median(r[m] for r in rs) for m in ("fps_compute", "fps_end_to_end")}
        for name, rs in runs.items()
    }
    return {
        "rate_hz_per_key": FLOOD_HZ,
        "rounds": rounds,
        "median": median,
        "fps_compute_ratio": round(median["flood"]["fps_compute"] / median["clean"]["fps_compute"], 3),
        "fps_end_to_end_ratio": round(
            median["flood"]["fps_end_to_end"] / median["clean"]["fps_end_to_end"], 3
        ),
        "same_fused_frames": all(r["fused"] == clean["fused"] for r in flooded),
        "same_map": all(r["maps"] == clean["maps"] for r in flooded),
        "mAP": {"clean": clean["mAP"], "flood": [r["mAP"] for r in flooded]},
        "sent": flooded[-1]["sent"],
        "rejected": flooded[-1]["rejected"],
        "meta_rejected": flooded[-1]["meta_rejected"],
        "control_rejected": clean["rejected"],
        "control_sent": clean["sent"],
    }


def faults(tmp: Path) -> dict:
    data, sequence = make_drive(tmp / "fault_data")
    out: dict = {}
    for name, run in (("rsu_restart", rsu_restart), ("router_restart", router_restart)):
        (tmp / name).mkdir()
        got = run(data, sequence, tmp / name)
        report = got.pop("report", None)
        if report is not None:
            got["mAP"] = round(report["accuracy"]["mAP"], 2)
        out[name] = got
        print(f"{name}: {got}")
    (tmp / "vehicle_kill").mkdir()
    kill = vehicle_kill(data, sequence, tmp / "vehicle_kill")
    out["vehicle_kill"] = {
        "finished_frames": kill["finished"],
        "report_exit": kill["report_exit"],
        "rebuilt_frames": kill["report"]["frames"] if kill["report"] else None,
        "rebuilt_mAP": round(kill["report"]["accuracy"]["mAP"], 2) if kill["report"] else None,
        "map_features": len(kill["map"]["features"]) if kill["map"] else None,
    }
    print(f"vehicle_kill: {out['vehicle_kill']}")
    links = [lossy_link(data, sequence, tmp / "blackout", 0.0, blackout=(1.0, 5.0))]
    links += [lossy_link(data, sequence, tmp / f"loss{int(loss * 100)}", loss) for loss in LOSSES]
    for row in links:
        print(
            f"loss {row['loss']:.0%} blackout {row['blackout']}: fused {row['fused']}/{row['frames'][0]} "
            f"mAP {row['mAP']:.2f} (vehicle-only {row['vehicle_only_mAP']:.2f})"
        )
    out["links"] = links
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2, help="clean and flooded drives, alternating")
    parser.add_argument("--record", default="trust", help="results/<name>.json")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        result = {"flood": flood_rounds(Path(tmp), args.rounds), "faults": faults(Path(tmp))}
    print(f"recorded {record(args.record, result)}")


if __name__ == "__main__":
    main()
