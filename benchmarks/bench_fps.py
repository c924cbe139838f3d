"""Vehicle-side compute FPS: front camera -> ego BEV -> fusion with an RSU message -> map decoder
-> the profile's stages -> vector map, batch 1, and the RSU side (cameras -> message) next to it.

    python -m benchmarks.bench_fps [--presets tiny paper-r18] [--checkpoints checkpoints/tiny-vi.pt]
                                   [--device cuda] [--iters 30] [--precisions fp32 bf16]
                                   [--memory-formats channels_last contiguous] [--record fps-NAME]

A preset is timed as the preset builds it (random weights, no fitted heads: its top pairs scored
by the line evidence); a checkpoint as it was shipped (its own network and weights, and its
default profile). Each model is timed in every precision and weight memory format asked for
(V2IHD.set_precision; build_network makes channels-last, the default), side by side in one run.
Inputs are synthetic; benchmarks/bench_pipeline.py times the stages on real frames.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

from benchmarks.common import record
from shared.checkpoint import load_pipeline
from shared.geometry import Pose
from shared.geometry.pose import camera_from_body_mount
from shared.model.config import PRECISION_NAMES, NetworkConfig, Precision, network_preset
from shared.model.v2i_hd import build_network
from shared.pipeline.config import HeadsConfig, network_only
from shared.pipeline.ground_tile import batch_tiles
from shared.pipeline.pipeline import FrameInputs, Heads, MapPipeline


def intrinsics(size: tuple[int, int], device: torch.device) -> torch.Tensor:
    """(3, 3) K of a ~70 deg horizontal field of view at (H, W) = size."""
    h, w = size
    f = 0.5 * w / 0.7
    return torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]], device=device)


def inputs(cfg: NetworkConfig, device: torch.device, rsu_cams: int = 2) -> dict:
    (h, w), (hr, wr) = cfg.image_size, cfg.rsu_input_size
    k, kr = intrinsics(cfg.image_size, device), intrinsics(cfg.rsu_input_size, device)
    front = camera_from_body_mount(Pose.from_xyz_ypr(1.6, 0.0, 1.5, 0.0, 0.03))
    pole = camera_from_body_mount(Pose.from_xyz_ypr(-15.0, 5.0, 8.0, -0.3, 0.5))
    n = cfg.max_rsu_cameras
    mask = torch.zeros(1, n, dtype=torch.bool, device=device)
    mask[0, :rsu_cams] = True

    def mat(p: Pose) -> torch.Tensor:
        return torch.tensor(p.as_matrix(), dtype=torch.float32, device=device)

    return {
        "front": torch.randn(1, 3, h, w, device=device),
        "front_intrinsics": k[None],
        "cam_from_ego": mat(front)[None],
        "rsu_images": torch.randn(1, n, 3, hr, wr, device=device),
        "rsu_intrinsics": kr.expand(1, n, 3, 3),
        "rsu_cam_from_grid": mat(pole).expand(1, n, 4, 4),
        "rsu_mask": mask,
        "grid_from_ego": mat(Pose.planar(-20.0, 5.0, 0.3))[None],
    }


def timed(fn: Callable[[], None], device: torch.device, iters: int) -> list[float]:
    times = []
    for i in range(iters + 3):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i >= 3:  # warm-up
            times.append(time.perf_counter() - start)
    return times


# --memory-formats name -> the weights' torch memory format
MEMORY_FORMATS = {"channels_last": torch.channels_last, "contiguous": torch.contiguous_format}


def bench(
    name: str,
    pipeline: MapPipeline,
    device: torch.device,
    iters: int,
    precision: Precision = "fp32",
    memory_format: str = "channels_last",
) -> dict:
    model = pipeline.network
    cfg = model.cfg
    model.to(device, memory_format=MEMORY_FORMATS[memory_format]).eval()
    model.set_precision(precision)
    x = inputs(cfg, device)
    with torch.no_grad():
        msg = model.encode_rsu(x["rsu_images"], x["rsu_intrinsics"], x["rsu_cam_from_grid"], x["rsu_mask"])
        heard, alone = torch.ones(1, dtype=torch.bool), torch.zeros(1, dtype=torch.bool)
        camera = (x["front"], x["front_intrinsics"], x["cam_from_ego"])
        cells = pipeline.tile_grid  # rendered by the RSU: not timed here
        tiles = batch_tiles({**x, "rsu_present": heard}, cells) if cells is not None else [None]
        with_rsu, without = FrameInputs(heard, *camera, tiles), FrameInputs(alone, *camera, [None])

        def vehicle() -> None:  # as the vehicle runs it
            pipeline.frame(model.encode_ego(*camera), with_rsu, msg, x["grid_from_ego"])

        def vehicle_only() -> None:
            pipeline.frame(model.encode_ego(*camera), without)

        def rsu() -> None:
            model.encode_rsu(x["rsu_images"], x["rsu_intrinsics"], x["rsu_cam_from_grid"], x["rsu_mask"])

        result = {
            "model": name,
            "view_transform": cfg.view_transform.kind,
            "rsu_cells": cfg.rsu_bev.to_grid().shape[0] * cfg.rsu_bev.to_grid().shape[1],
            "device": torch.cuda.get_device_name(0) if device.type == "cuda" else "cpu",
            "threads": torch.get_num_threads(),
            "precision": precision,
            "memory_format": memory_format,
            "image_size": list(cfg.image_size),
            "rsu_image_size": list(cfg.rsu_input_size),
            "pipeline": pipeline.cfg.model_dump(mode="json"),
        }
        for key, fn in (("vehicle_vi", vehicle), ("vehicle_only", vehicle_only), ("rsu_2cams", rsu)):
            t = statistics.median(timed(fn, device, iters))
            result[key] = {"ms": round(t * 1e3, 2), "fps": round(1 / t, 2)}
    return result


def alternating_ms(
    fns: dict[str, Callable[[], object]], device: torch.device, iters: int, rounds: int
) -> dict[str, float]:
    """Median ms of each function, timed in ``rounds`` alternating rounds of ``iters`` calls, so
    that all of them see the same minutes of a noisy machine."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for key, fn in fns.items():
            times[key] += timed(fn, device, iters)
    return {k: round(statistics.median(v) * 1e3, 2) for k, v in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="*", default=["tiny"])
    parser.add_argument("--checkpoints", nargs="*", type=Path, default=[Path("checkpoints/tiny-vi.pt")])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--precisions", nargs="+", choices=PRECISION_NAMES, default=["fp32"])
    parser.add_argument(
        "--memory-formats", nargs="+", choices=list(MEMORY_FORMATS), default=["channels_last"]
    )
    parser.add_argument("--record", help="results/<name>.json to write (default fps, or fps_gpu on a GPU)")
    args = parser.parse_args()
    device = torch.device(args.device)
    models = []
    for preset in args.presets:
        cfg = network_preset(preset)
        models.append((preset, MapPipeline(build_network(cfg), Heads(HeadsConfig(), cfg), network_only())))
    models += [(str(c), load_pipeline(c)[0]) for c in args.checkpoints]
    rows = [
        bench(name, model, device, args.iters, p, f)
        for name, model in models
        for p in args.precisions
        for f in args.memory_formats
    ]
    for r in rows:
        print(
            f"{r['model']:<24} {r['view_transform']:<4} {r['device']:<6} {r['precision']:<4} "
            f"{r['memory_format']:<13} "
            f"vehicle V&I {r['vehicle_vi']['fps']:7.2f} FPS "
            f"({r['vehicle_vi']['ms']} ms)  vehicle-only {r['vehicle_only']['fps']:7.2f} FPS  "
            f"RSU (2 cams) {r['rsu_2cams']['fps']:7.2f} FPS"
        )
    name = args.record or ("fps" if device.type == "cpu" else "fps_gpu")
    print(f"recorded {record(name, {'rows': rows, 'paper': 'V&I R18 18.8 FPS on an RTX 3090'})}")


if __name__ == "__main__":
    main()
