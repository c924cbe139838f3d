"""How much of the map each side can see at all: the ceiling on what fusion can add.

For every GT line cell of the ego BEV (the `bev_mask` the model is trained on), whether it is
in the field of view of the ego front camera (within the ego grid) and of any RSU camera
(within the model's RSU grid), by class. Field of view only: occlusion by vehicles and image
resolution at range make the real visibility lower still.

    python -m benchmarks.bench_coverage --data data/tiny [--split val] [--every 5]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import record
from shared.data.loader import V2IDataset
from shared.data.sample import Sample
from shared.map_elements import CLASSES
from shared.model.config import network_preset
from shared.model.inputs import scaled_intrinsics, targets_of
from shared.model.projection import project_points

SIDES = ("ego", "rsu", "either")


def project_ground(
    points_ego: np.ndarray,
    sample: Sample,
    size_hw: tuple[int, int],
    rsu_size_hw: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2) ego-frame ground points -> pixels (1 + Nr, P, 2) float64 and valid (1 + Nr, P) in
    the front camera (row 0, at input size ``size_hw``) and each RSU camera (at ``rsu_size_hw``,
    default the same)."""
    pts = torch.from_numpy(np.concatenate([points_ego, np.zeros((len(points_ego), 1))], 1)).float()
    sizes = [size_hw] + [rsu_size_hw or size_hw] * len(sample.roadside)
    views = [sample.front] + [r.view for r in sample.roadside]
    cams = [sample.camera_from_ego] + [
        r.view.camera.camera_from_world @ sample.ego_pose for r in sample.roadside
    ]
    uvs, valids = [], []
    for view, cam, size in zip(views, cams, sizes, strict=True):
        k = torch.tensor(scaled_intrinsics(view, size), dtype=torch.float32)[None, None]
        pose = torch.tensor(cam.as_matrix(), dtype=torch.float32)[None, None]
        uv, valid = project_points(pts, k, pose, size)  # (1, 1, P, 2), (1, 1, P)
        uvs.append(uv[0, 0].double().numpy())
        valids.append(valid[0, 0].numpy())
    return np.stack(uvs), np.stack(valids)


def in_view(
    points_ego: np.ndarray, sample: Sample, size_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2) ego-frame ground points -> (seen by the front camera (P,), by any RSU camera (P,))."""
    _, valid = project_ground(points_ego, sample, size_hw)
    return valid[0], valid[1:].any(0) if len(valid) > 1 else np.zeros(len(points_ego), bool)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/tiny"))
    parser.add_argument("--split", default="val")
    parser.add_argument("--every", type=int, default=5, help="use every N-th sample")
    args = parser.parse_args()
    cfg = network_preset("tiny")
    ego_grid, rsu_grid = cfg.ego_bev.to_grid(), cfg.rsu_bev.to_grid()
    ds = V2IDataset(args.data, split=args.split)
    cells = ego_grid.cell_centers().reshape(-1, 2)  # (He * We, 2) ego-frame metres
    counts = {c.value: np.zeros(4, np.int64) for c in CLASSES}  # cells, ego, rsu, either
    cams = []
    for i in range(0, len(ds), args.every):
        sample = ds[i]
        mask = targets_of(sample.gt, ego_grid, cfg.decoder.points)["bev_mask"].numpy() > 0  # (K, H, W)
        ego_sees, rsu_sees = in_view(cells, sample, cfg.image_size)
        if sample.rsu_grids:
            grid_from_ego = sample.rsu_grids[0].world_from_grid.inverse() @ sample.ego_pose
            rsu_sees &= rsu_grid.contains(grid_from_ego.transform_points(cells))
        cams.append(len(sample.roadside))
        for cls in CLASSES:
            on = mask[cls.index].reshape(-1)
            counts[cls.value] += [
                on.sum(),
                (on & ego_sees).sum(),
                (on & rsu_sees).sum(),
                (on & (ego_sees | rsu_sees)).sum(),
            ]
    rows = {}
    for name, (n, *seen) in {**counts, "all": np.sum(list(counts.values()), axis=0)}.items():
        rows[name] = {
            "cells": int(n),
            **{k: round(v / max(n, 1), 3) for k, v in zip(SIDES, seen, strict=True)},
        }
        shares = "  ".join(f"{k} {rows[name][k]:.2f}" for k in SIDES)
        print(f"{name:<14} {n:7d} GT cells   in view: {shares}")
    print(f"RSU cameras per sample: {np.bincount(cams).tolist()} (index = number of cameras)")
    path = record(
        "coverage",
        {
            "data": str(args.data),
            "split": args.split,
            "samples": len(cams),
            "rsu_cameras_histogram": np.bincount(cams).tolist(),
            "classes": rows,
        },
    )
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
