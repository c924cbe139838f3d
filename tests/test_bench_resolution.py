"""The resolution benchmark's geometry: one pixel's ground footprint across an element."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.bench_resolution import metres_per_pixel, normals
from shared.data.loader import V2IDataset
from shared.model.inputs import scaled_intrinsics


def test_normals_are_unit_and_perpendicular() -> None:
    line = np.stack([np.linspace(0, 10, 6), np.zeros(6)], 1)
    assert np.allclose(normals(line, closed=False), [[0.0, 1.0]] * 6)
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    n = normals(square, closed=True)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)


def test_depth_footprint_matches_the_pinhole_formula(small_dataset: Path) -> None:
    """Straight ahead on flat ground, a pixel row spans about d^2 / (h * f) metres of depth."""
    sample = V2IDataset(small_dataset, split="val")[0]
    size_hw = (144, 256)
    cam_in_ego = sample.camera_from_ego.inverse().translation
    height, fy = cam_in_ego[2], scaled_intrinsics(sample.front, size_hw)[1, 1]
    distances = np.array([10.0, 20.0])
    points = np.stack([cam_in_ego[0] + distances, np.full(2, cam_in_ego[1])], 1)
    across = np.tile([[1.0, 0.0]], (2, 1))  # the normal of a stop line straight ahead: depth
    front = metres_per_pixel(points, across, sample, (size_hw, size_hw))[0]
    # the camera is pitched a few degrees down, so the formula holds to ~15%
    assert front == pytest.approx(distances**2 / (height * fy), rel=0.15)
    assert front[1] > 3.5 * front[0]  # quadratic in distance
    behind = metres_per_pixel(-points, across, sample, (size_hw, size_hw))[0]
    assert np.isinf(behind).all()  # out of view


def test_rsu_cameras_at_twice_the_input_see_half_the_metres_per_pixel(small_dataset: Path) -> None:
    ds = V2IDataset(small_dataset, split="val")
    sample = next(s for s in (ds[i] for i in range(len(ds))) if s.roadside)
    # points the RSU sees: its cameras look at the junction, so take GT points in their view
    points = np.concatenate([e.resampled(20) for e in sample.gt])
    normal = np.tile([[1.0, 0.0]], (len(points), 1))
    small, large = (144, 256), (288, 512)
    same = metres_per_pixel(points, normal, sample, (small, small))
    finer = metres_per_pixel(points, normal, sample, (small, large))
    seen = np.isfinite(same[1:])
    assert seen.any(), "no GT point in any RSU camera's view"
    np.testing.assert_array_equal(finer[0], same[0])  # the front camera's input is unchanged
    np.testing.assert_allclose(finer[1:][seen], same[1:][seen] / 2, rtol=0.02)
