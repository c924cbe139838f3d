"""What the RSU's ground tile costs: bytes on the link, RSU time to render it, vehicle time to
decode it, and how much of the tile its cameras see.

Over val samples of a dataset, for the tile a checkpoint's refiner reads (shared/model/
ground_tile.py): the PNG message's size; the renderer's one-time set-up for a camera rig and
each frame's render from the cameras' inputs (the RSU keeps one renderer per rig); the PNG
encode and the vehicle's decode; the share of cells some camera sees.

    python -m benchmarks.bench_tile --checkpoint checkpoints/tiny-vi.pt --data data/tiny [--every 10]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from benchmarks.common import record
from shared.checkpoint import read_checkpoint
from shared.data.loader import V2IDataset
from shared.geometry import Pose
from shared.metrics.report import percentiles
from shared.model.inputs import rsu_inputs
from shared.pipeline.ground_tile import TileRenderer, tile_grid
from shared.wire import (
    GridSpec,
    PoseSpec,
    TileHeader,
    decode_message,
    decode_tile,
    encode_message,
    encode_tile,
)


def ms_since(start: float) -> float:
    return (time.perf_counter() - start) * 1e3


def measure(checkpoint: Path, data: Path, every: int) -> dict:
    ckpt = read_checkpoint(checkpoint)
    if ckpt.heads.tile_m == 0:
        raise SystemExit(f"{checkpoint}: its refiners read no ground tile (strip_refiner.rsu_tile_m is 0)")
    cfg = ckpt.network
    grid = tile_grid(cfg.rsu_bev.to_grid(), ckpt.heads.tile_m)
    ds = V2IDataset(data, "val")
    rows: dict[str, list[float]] = {
        k: [] for k in ("bytes", "setup_ms", "render_ms", "png_ms", "decode_ms", "seen")
    }
    for i in range(0, len(ds), every):
        sample = ds[i]
        if not sample.rsu_grids:
            continue
        views = [r.view for r in sample.roadside]
        x = rsu_inputs(views, [ds.load_image(v) for v in views], sample.rsu_grids[0].world_from_grid, cfg)
        start = time.perf_counter()
        renderer = TileRenderer(
            x["rsu_intrinsics"], x["rsu_cam_from_grid"], x["rsu_mask"], grid, cfg.rsu_input_size
        )
        rows["setup_ms"].append(ms_since(start))
        start = time.perf_counter()
        tile = renderer(x["rsu_images"]).numpy()
        rows["render_ms"].append(ms_since(start))
        start = time.perf_counter()
        header = TileHeader(
            rsu_id="rsu",
            seq=i,
            capture_ts_us=0,
            grid=GridSpec.of(grid),
            world_from_grid=PoseSpec.of(Pose.identity()),
        )
        data_bytes = encode_message("tile", header, encode_tile(tile))
        rows["png_ms"].append(ms_since(start))
        start = time.perf_counter()
        decode_tile(decode_message(data_bytes).payload, grid.shape)
        rows["decode_ms"].append(ms_since(start))
        rows["bytes"].append(len(data_bytes))
        rows["seen"].append(float((tile > 0).mean()))
    if not rows["bytes"]:
        raise SystemExit(f"{data}: no val sample has roadside cameras")
    result = {k: percentiles(v) for k, v in rows.items()}
    result["tiles"] = len(rows["bytes"])
    result["tile_cells"] = list(grid.shape)
    result["tile_m"] = grid.resolution
    # at 1 tile a second, what the link carries for it
    result["mbps_at_1hz"] = round(statistics.mean(rows["bytes"]) * 8 / 1e6, 3)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("checkpoints/tiny-vi.pt"))
    parser.add_argument("--data", type=Path, default=Path("data/tiny"))
    parser.add_argument("--every", type=int, default=10, help="every N-th val sample")
    parser.add_argument("--record", default="tile")
    args = parser.parse_args()
    torch.set_num_threads(1)  # as the RSU process runs (v2i rsu --threads 1)
    result = measure(args.checkpoint, args.data, args.every)
    for key in ("bytes", "setup_ms", "render_ms", "png_ms", "decode_ms", "seen"):
        print(f"{key:<10} p50 {result[key]['p50']:>10.3f}   p99 {result[key]['p99']:>10.3f}")
    tiles, cells, mbps = result["tiles"], result["tile_cells"], result["mbps_at_1hz"]
    print(f"{tiles} tiles of {cells} cells; {mbps} Mbps at one a second")
    where = {"checkpoint": str(args.checkpoint), "data": str(args.data)}
    print(f"recorded {record(args.record, {**where, **result})}")


if __name__ == "__main__":
    main()
