"""What an RSU message costs the vehicle, stage by stage: the vehicle's half after its own BEV
(``decode_map``) with and without a message, and the stages the message adds, batch 1.

    python -m benchmarks.bench_fusion_cost [--checkpoint checkpoints/tiny-vi.pt] [--iters 60]
                                           [--precision fp32] [--record fusion-cost]

Stages, each timed alone on the tensors the full path gives it (medians over ``--iters``):
- ``decompressor``: the received message (C' channels, the whole RSU grid) -> C channels;
- ``decompressor_window``: the same on the smallest window of RSU cells the ego grid samples
  (plus the decompressor's reach), what a windowed decompression would cost;
- ``warp``: features and confidence into the ego grid (two grid_samples);
- ``fusion`` / ``fusion_vehicle_only``: UncertaintyFusion with the warped message / without.
The rounds alternate stage by stage, so a slow minute of the machine hits every stage alike.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import torch

from benchmarks.bench_fps import inputs, timed
from benchmarks.common import record
from shared.checkpoint import load_network, read_checkpoint
from shared.model.config import PRECISION_NAMES

REACH = 2  # cells: the decompressor's two 3 x 3 convolutions


def sampled_window(coords: torch.Tensor, shape: tuple[int, int], margin: int) -> tuple[slice, slice]:
    """grid_sample coordinates (B, He, We, 2) into a (Hr, Wr) map -> the rows and columns of the
    cells any of them reads (bilinear, align_corners=False), widened by ``margin``."""
    h, w = shape
    col = ((coords[..., 0] + 1) * w - 1) / 2
    row = ((coords[..., 1] + 1) * h - 1) / 2
    reads = (col > -1) & (col < w) & (row > -1) & (row < h)

    def span(x: torch.Tensor, size: int) -> slice:
        lo, hi = int(x[reads].min().floor()) - margin, int(x[reads].max().floor()) + 1 + margin
        return slice(max(lo, 0), min(hi + 1, size))

    return span(row, h), span(col, w)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("checkpoints/tiny-vi.pt"))
    parser.add_argument("--iters", type=int, default=60)
    parser.add_argument("--precision", choices=PRECISION_NAMES, default="fp32")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--record", default="fusion-cost", help="results/<name>.json to write")
    args = parser.parse_args()
    device = torch.device(args.device)
    model = load_network(read_checkpoint(args.checkpoint), device)
    model.set_precision(args.precision)
    x = inputs(model.cfg, device)
    with torch.no_grad():
        message = model.encode_rsu(
            x["rsu_images"], x["rsu_intrinsics"], x["rsu_cam_from_grid"], x["rsu_mask"]
        )
        ego = model.encode_ego(x["front"], x["front_intrinsics"], x["cam_from_ego"])
        grid_from_ego = x["grid_from_ego"]
        features, confidence = message[:, :-1], message[:, -1:]
        decoded = model.decompressor(features)
        warped, valid = model.warp(decoded, grid_from_ego)
        conf, _ = model.warp(confidence, grid_from_ego)
        rows, cols = sampled_window(model.warp.coords(grid_from_ego), features.shape[-2:], REACH)
        window = features[..., rows, cols].contiguous(memory_format=torch.channels_last)
        stages = {
            "decode_map_vi": lambda: model.decode_map(ego, message, grid_from_ego),
            "decode_map_vehicle_only": lambda: model.decode_map(ego),
            "decompressor": lambda: model.decompressor(features),
            "decompressor_window": lambda: model.decompressor(window),
            "warp": lambda: (model.warp(decoded, grid_from_ego), model.warp(confidence, grid_from_ego)),
            "fusion": lambda: model.fusion(ego, warped, conf, valid),
            "fusion_vehicle_only": lambda: model.fusion(ego, None, None, None),
        }
        times: dict[str, list[float]] = {k: [] for k in stages}
        rounds = 6
        for _ in range(rounds):
            for name, fn in stages.items():
                times[name] += timed(fn, device, max(1, args.iters // rounds))
    ms = {k: round(statistics.median(v) * 1e3, 2) for k, v in times.items()}
    shape = {
        "rsu_cells": list(features.shape[-2:]),
        "window_cells": [rows.stop - rows.start, cols.stop - cols.start],
    }
    for name, value in ms.items():
        print(f"{name:<24} {value:7.2f} ms")
    extra = ms["decode_map_vi"] - ms["decode_map_vehicle_only"]
    print(f"message over vehicle-only: {extra:.2f} ms; window {shape}")
    result = {
        "checkpoint": str(args.checkpoint),
        "device": str(device),
        "threads": torch.get_num_threads(),
        "precision": args.precision,
        "ms": ms,
        **shape,
    }
    print(f"recorded {record(args.record, result)}")


if __name__ == "__main__":
    main()
