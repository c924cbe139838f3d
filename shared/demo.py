"""`v2i demo`: the whole system on one machine in under a few minutes.

A fresh tiny dataset (intersections the shipped checkpoint never saw), one RSU over an
emulated 6 Mbps DSRC link, one vehicle fusing its features and one vehicle-only, all
separate processes through a router on loopback; then the report and a few pictures.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2

from shared.data.loader import V2IDataset
from shared.data.synthetic.config import load_config
from shared.data.synthetic.generate import generate
from shared.data.viz import SHOW_SCORE, sample_figure
from shared.launch import RsuSpec, Scenario, VehicleSpec, format_summary, launch
from shared.map_elements import MapElement
from shared.metrics.report import format_report

# One val drive of 24 frames (the preset's drives have 8): on 8 frames a single crossing moves
# the mAP by ten points and V&I came out below vehicle-only; 24 still make a noisy score, which
# the demo says, but take about 40 s in all.
DEMO_DRIVE = {"frames_per_sequence": 24, "train_samples": 24, "val_samples": 24}


def run_demo(out: Path, checkpoint: Path, seed: int, port: int) -> int:
    if not checkpoint.is_file():
        print(f"error: {checkpoint}: checkpoint is missing (the repo ships checkpoints/tiny-vi.pt)")
        return 2
    start = time.perf_counter()
    data = out / "data"
    index = generate(load_config("demo", seed=seed, **DEMO_DRIVE), data, overwrite=True, progress=False)
    print(f"generated {len(index.samples)} samples in {data}")
    ds = V2IDataset(data, split="val")
    sequence = ds[0].sequence
    scenario = Scenario(
        name="demo",
        data=data,
        checkpoint=checkpoint,
        port=port,
        start_delay_s=12,
        rsus=[
            RsuSpec(sequence=sequence, link="dsrc-6mbps")  # the default codec: int8, deltas, zstd
        ],
        vehicles=[
            VehicleSpec(sequence=sequence, sync="async"),  # uses the newest RSU frame, whatever its age
            VehicleSpec(sequence=sequence, use_rsu=False),
        ],
    )
    summary = launch(scenario, out / "run")
    for name, report in zip(("V&I (with RSU)", "vehicle only"), summary["vehicles"], strict=True):
        print(f"\n=== {name} ===")
        print(format_report(report) if "error" not in report else report["error"])
    print()
    print(format_summary(summary))
    frames = len(ds)
    print(
        f"\n(one drive of {frames} frames, the default profile: its mAP moves by several points with a "
        "single element; the held-out benchmark is in docs/BENCHMARKS.md)"
    )
    pictures(ds, out / "run" / "vehicle0" / "frames.jsonl", out)
    print(f"\ndemo finished in {time.perf_counter() - start:.0f} s; pictures and reports in {out}")
    return 0 if all(c == 0 for c in summary["exit_codes"]) else 1


def pictures(
    ds: V2IDataset, frames_jsonl: Path, out: Path, count: int = 3, min_score: float = SHOW_SCORE
) -> None:
    """The vehicle's own predictions over the cameras and in BEV, next to the GT."""
    if not frames_jsonl.is_file():
        return
    lines = frames_jsonl.read_text().splitlines()
    by_token = {ds.refs[i].token: i for i in range(len(ds))}
    for line in lines[:: max(1, len(lines) // count)][:count]:
        frame = json.loads(line)
        sample = ds[by_token[frame["token"]]]
        preds = [MapElement(v["cls"], v["pts"]) for v in frame["vectors"] if v["score"] >= min_score]
        figure = sample_figure(
            sample,
            ds.load_image(sample.front),
            [ds.load_image(r.view) for r in sample.roadside],
            predictions=preds,
        )
        cv2.imwrite(str(out / f"{sample.token}.png"), figure)
