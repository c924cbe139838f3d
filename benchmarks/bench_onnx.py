"""onnxruntime against PyTorch on the CPU, side by side, for each half of a checkpoint.

The checkpoint is exported (``v2i export``) into a temporary folder; then every frame of a few
real val samples runs through both runtimes in turn, batch 1, each on ``--threads`` threads:

    rsu           encode_rsu: the RSU's cameras -> the message
    vehicle_ego   encode_ego: the front camera -> the ego BEV
    vehicle_map   decode_map with the message: fusion, BEV encoder, decoder
    vehicle       both vehicle graphs: what the vehicle's network costs per frame
    vehicle_frame the whole default-profile frame (decode_map and its stages; the heads' cores
                  on onnxruntime, the sampling around them in PyTorch), from the ego BEV

    python -m benchmarks.bench_onnx [--checkpoint checkpoints/tiny-vi.pt] [--frames 20]

Records benchmarks/results/onnx.json.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

from benchmarks.common import record
from shared.checkpoint import load_pipeline
from shared.data.loader import V2IDataset
from shared.export.onnx_graphs import export_checkpoint
from shared.export.onnx_runtime import onnx_pipeline
from shared.model.inputs import collate, encode
from shared.pipeline.pipeline import FrameInputs, MapPipeline

STAGES = ("rsu", "vehicle_ego", "vehicle_map", "vehicle", "vehicle_frame")
GOAL = 1.3  # onnxruntime over PyTorch on the vehicle half


def frame_calls(pipeline: MapPipeline, ds: V2IDataset, i: int) -> dict[str, Callable[[], object]]:
    """Each stage of sample ``i`` as a call without arguments, on ``pipeline``'s runtime."""
    s, net = ds[i], pipeline.network
    images = [ds.load_image(r.view) for r in s.roadside]
    batch = collate([encode(s, ds.load_image(s.front), images, net.cfg)])
    rsu = tuple(batch[k] for k in ("rsu_images", "rsu_intrinsics", "rsu_cam_from_grid", "rsu_mask"))
    front = tuple(batch[k] for k in ("front", "front_intrinsics", "cam_from_ego"))
    pose = batch["grid_from_ego"]
    with torch.no_grad():
        message, ego = net.encode_rsu(*rsu), net.encode_ego(*front)
    inputs = FrameInputs(torch.tensor([True]), *front, [None])
    return {
        "rsu": lambda: net.encode_rsu(*rsu),
        "vehicle_ego": lambda: net.encode_ego(*front),
        "vehicle_map": lambda: net.decode_map(ego, message, pose),
        "vehicle": lambda: net.decode_map(net.encode_ego(*front), message, pose),
        "vehicle_frame": lambda: pipeline.frame(ego, inputs, message, pose),
    }


def timed_ms(call: Callable[[], object]) -> float:
    start = time.perf_counter()
    with torch.no_grad():
        call()
    return (time.perf_counter() - start) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=Path("checkpoints/tiny-vi.pt"))
    ap.add_argument("--data", type=Path, default=Path("data/tiny"))
    ap.add_argument("--frames", type=int, default=20, help="val samples (each timed --repeats times)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ds = V2IDataset(args.data, split="val")
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        export_checkpoint(args.checkpoint, Path(folder))
        export_s = time.perf_counter() - start
        runtimes = {
            "torch": load_pipeline(args.checkpoint)[0],
            "onnxruntime": onnx_pipeline(
                load_pipeline(args.checkpoint)[0], Path(folder), args.checkpoint, args.threads
            ),
        }
        times: dict[str, dict[str, list[float]]] = {r: {s: [] for s in STAGES} for r in runtimes}
        step = max(1, len(ds) // args.frames)
        for i in range(0, step * args.frames, step):
            calls = {name: frame_calls(p, ds, i) for name, p in runtimes.items()}
            for stage in STAGES:  # the two runtimes in turn, so that the machine's drift hits both
                for _ in range(args.repeats):
                    for name in runtimes:
                        times[name][stage].append(timed_ms(calls[name][stage]))
    result = {
        "checkpoint": str(args.checkpoint),
        "threads": args.threads,
        "frames": args.frames,
        "repeats": args.repeats,
        "export_s": round(export_s, 1),
        "stages": {
            stage: {
                **{
                    f"{name}_ms": round(statistics.median(times[name][stage][args.repeats :]), 2)
                    for name in runtimes
                },
            }
            for stage in STAGES
        },
    }
    for row in result["stages"].values():
        row["speedup"] = round(row["torch_ms"] / row["onnxruntime_ms"], 3)
    vehicle = result["stages"]["vehicle"]["speedup"]
    result["goal"] = {"vehicle_speedup": GOAL, "met": vehicle >= GOAL}
    print(
        f"{'stage':<14} {'torch ms':>9} {'onnxruntime ms':>15} {'speedup':>8}"
        f"   ({args.threads} threads, batch 1)"
    )
    for stage, row in result["stages"].items():
        print(f"{stage:<14} {row['torch_ms']:>9.2f} {row['onnxruntime_ms']:>15.2f} {row['speedup']:>7.2f}x")
    print(f"vehicle half: {vehicle:.2f}x (goal {GOAL}x: {'met' if vehicle >= GOAL else 'NOT met'})")
    print(f"recorded {record('onnx', result)}")


if __name__ == "__main__":
    main()
