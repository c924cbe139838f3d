"""The fusion-cost benchmark's window: every RSU cell the ego grid reads lies inside it."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from benchmarks.bench_fusion_cost import sampled_window
from shared.geometry import BevGrid, Pose
from shared.model.fusion import RsuWarp


def test_the_window_holds_every_cell_the_warp_reads() -> None:
    ego, rsu = BevGrid(15, 5, 6, 6, 0.5), BevGrid(20, 20, 20, 20, 1.0)
    warp = RsuWarp(ego, rsu)
    for pose in (Pose.planar(3.0, -2.0, 0.4), Pose.planar(17.0, 10.0, -1.1)):  # inside / over an edge
        coords = warp.coords(torch.tensor(pose.as_matrix(), dtype=torch.float32)[None])
        rows, cols = sampled_window(coords, rsu.shape, margin=0)
        assert 0 < (rows.stop - rows.start) * (cols.stop - cols.start) < rsu.shape[0] * rsu.shape[1]
        full = torch.randn(1, 3, *rsu.shape)
        only = torch.zeros_like(full)
        only[..., rows, cols] = full[..., rows, cols]
        want = F.grid_sample(full, coords, align_corners=False)
        torch.testing.assert_close(F.grid_sample(only, coords, align_corners=False), want, rtol=0, atol=0)
        # the window is tight: without its first row or column some sample changes
        for cut in ((..., rows.start, slice(None)), (..., slice(None), cols.start)):
            shrunk = only.clone()
            shrunk[cut] = 0
            assert not torch.equal(F.grid_sample(shrunk, coords, align_corners=False), want)
