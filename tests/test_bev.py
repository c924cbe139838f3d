"""Tests for shared.geometry.bev: BEV grid conventions and grid-to-grid warping."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from shared.geometry.bev import BevGrid, frame_to_world, warp_grid, world_to_frame
from shared.geometry.pose import Pose


def index_tensor(grid: BevGrid) -> torch.Tensor:
    """(1, 2, H, W) float64 tensor whose channels hold each cell's own (row, col)."""
    h, w = grid.shape
    rows, cols = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )
    return torch.stack([rows, cols])[None]


def sample(tensor: torch.Tensor, coords: np.ndarray, mode: str = "bilinear") -> np.ndarray:
    """grid_sample a (1, C, H, W) tensor at (..., 2) coords -> (..., C) numpy."""
    lead = coords.shape[:-1]
    grid = torch.from_numpy(np.ascontiguousarray(coords.reshape(1, -1, 1, 2))).to(tensor.dtype)
    out = F.grid_sample(tensor, grid, mode=mode, padding_mode="zeros", align_corners=False)
    return out[0, :, :, 0].T.numpy().reshape(*lead, tensor.shape[1])


# --------------------------------------------------------------------------- construction


def test_default_grid_shape_and_ranges():
    g = BevGrid()
    assert (g.front, g.rear, g.left, g.right, g.resolution) == (30.0, 30.0, 15.0, 15.0, 0.15)
    assert g.shape == (400, 200)
    assert g.x_range == (-30.0, 30.0)
    assert g.y_range == (-15.0, 15.0)


def test_asymmetric_grid_shape():
    g = BevGrid(front=10.0, rear=0.0, left=4.0, right=6.0, resolution=0.5)
    assert g.shape == (20, 20)
    assert g.x_range == (0.0, 10.0)
    assert g.y_range == (-6.0, 4.0)


def test_shape_rounds_instead_of_truncating():
    # 0.7 / 0.1 is 6.999999999999999 in floating point: the grid still has 7 cells.
    assert BevGrid(front=0.3, rear=0.4, left=0.3, right=0.4, resolution=0.1).shape == (7, 7)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"front": 0.0, "rear": 0.0},
        {"left": -5.0, "right": 5.0},
        {"resolution": 0.0},
        {"resolution": -0.1},
    ],
)
def test_invalid_grid_raises(kwargs):
    with pytest.raises(ValueError):
        BevGrid(**kwargs)


# --------------------------------------------------------------------------- metric <-> grid


@pytest.mark.parametrize(
    ("xy", "rc"),
    [
        ((30.0, 15.0), (-0.5, -0.5)),  # front-left corner of the range
        ((-30.0, -15.0), (399.5, 199.5)),  # rear-right corner
        ((30.0 - 0.075, 15.0 - 0.075), (0.0, 0.0)),  # centre of the first cell
        ((0.0, 0.0), (199.5, 99.5)),  # origin sits on a cell corner
        ((0.075, 0.075), (199.0, 99.0)),
        ((30.0, -15.0), (-0.5, 199.5)),  # front-right: right is the last column
        ((-30.0, 15.0), (399.5, -0.5)),  # rear-left: rear is the last row
    ],
)
def test_metric_to_grid_hand_values(xy, rc):
    g = BevGrid()
    np.testing.assert_allclose(g.metric_to_grid(np.array(xy)), rc, atol=1e-9)
    np.testing.assert_allclose(g.grid_to_metric(np.array(rc)), xy, atol=1e-9)


def test_forward_is_up_and_left_is_left():
    g = BevGrid()
    base = g.metric_to_grid(np.array([0.0, 0.0]))
    ahead = g.metric_to_grid(np.array([1.5, 0.0]))
    left = g.metric_to_grid(np.array([0.0, 1.5]))
    np.testing.assert_allclose(ahead - base, [-10.0, 0.0])
    np.testing.assert_allclose(left - base, [0.0, -10.0])


def test_metric_grid_round_trip():
    g = BevGrid(front=12.0, rear=8.0, left=5.0, right=7.0, resolution=0.25)
    xy = np.random.default_rng(0).uniform([-10, -9], [14, 6], size=(4, 6, 2))
    rc = g.metric_to_grid(xy)
    assert rc.shape == (4, 6, 2)
    np.testing.assert_allclose(g.grid_to_metric(rc), xy, atol=1e-12)
    np.testing.assert_allclose(g.metric_to_grid(g.grid_to_metric(rc)), rc, atol=1e-9)


def test_cell_centers():
    g = BevGrid()
    c = g.cell_centers()
    assert c.shape == (400, 200, 2)
    np.testing.assert_allclose(c[0, 0], [29.925, 14.925])
    np.testing.assert_allclose(c[399, 199], [-29.925, -14.925])
    np.testing.assert_allclose(c[1, 0] - c[0, 0], [-0.15, 0.0])
    np.testing.assert_allclose(c[0, 1] - c[0, 0], [0.0, -0.15])
    # Integers are cell centres: metric_to_grid of the centres gives back the indices.
    rc = g.metric_to_grid(c)
    rows, cols = np.meshgrid(np.arange(400), np.arange(200), indexing="ij")
    np.testing.assert_allclose(rc, np.stack([rows, cols], axis=-1), atol=1e-9)
    assert g.contains(c).all()


def test_contains_edges_included():
    g = BevGrid()
    pts = np.array(
        [
            [30.0, 15.0],
            [-30.0, -15.0],
            [0.0, 0.0],
            [30.0 + 1e-9, 0.0],
            [-30.0 - 1e-9, 0.0],
            [0.0, 15.0 + 1e-9],
            [0.0, -15.0 - 1e-9],
            [100.0, 100.0],
        ]
    )
    assert g.contains(pts).tolist() == [True, True, True, False, False, False, False, False]
    assert g.contains(np.zeros((3, 5, 2))).shape == (3, 5)


def test_corners():
    g = BevGrid(front=10.0, rear=2.0, left=3.0, right=4.0, resolution=0.5)
    c = g.corners()
    np.testing.assert_allclose(c, [[10.0, 3.0], [-2.0, 3.0], [-2.0, -4.0], [10.0, -4.0]])
    assert g.contains(c).all()
    # Counter-clockwise: positive signed (shoelace) area equal to the range's area.
    x, y = c[:, 0], c[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    assert area == pytest.approx(12.0 * 7.0)


# --------------------------------------------------------------------------- normalize


def test_normalize_hand_values():
    g = BevGrid()
    np.testing.assert_allclose(g.normalize(np.array([-30.0, -15.0])), [0.0, 0.0])
    np.testing.assert_allclose(g.normalize(np.array([30.0, 15.0])), [1.0, 1.0])
    np.testing.assert_allclose(g.normalize(np.array([0.0, 0.0])), [0.5, 0.5])
    np.testing.assert_allclose(g.normalize(np.array([15.0, -7.5])), [0.75, 0.25])


def test_normalize_asymmetric_and_round_trip():
    g = BevGrid(front=40.0, rear=10.0, left=5.0, right=15.0, resolution=0.5)
    np.testing.assert_allclose(g.normalize(np.array([0.0, 0.0])), [0.2, 0.75])
    xy = np.random.default_rng(1).uniform([-10, -15], [40, 5], size=(7, 2))
    n = g.normalize(xy)
    assert np.all((n >= 0) & (n <= 1))
    np.testing.assert_allclose(g.denormalize(n), xy, atol=1e-12)
    corners = g.denormalize(np.array([[0.0, 0.0], [1.0, 1.0]]))
    np.testing.assert_allclose(corners, [[-10.0, -15.0], [40.0, 5.0]])


# --------------------------------------------------------------------------- grid_sample


def test_to_grid_sample_hand_values():
    g = BevGrid()
    # Range corners map to the outer edges of the tensor in align_corners=False convention.
    np.testing.assert_allclose(g.to_grid_sample(np.array([30.0, 15.0])), [-1.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(g.to_grid_sample(np.array([-30.0, -15.0])), [1.0, 1.0], atol=1e-12)
    # u runs along W (columns, i.e. -y), v along H (rows, i.e. -x).
    np.testing.assert_allclose(g.to_grid_sample(np.array([30.0, -15.0])), [1.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(g.to_grid_sample(np.array([0.0, 0.0])), [0.0, 0.0], atol=1e-12)


def test_to_grid_sample_agrees_with_torch_nearest_at_cell_centres():
    g = BevGrid()
    tensor = index_tensor(g)
    coords = g.to_grid_sample(g.cell_centers())
    out = sample(tensor, coords, mode="nearest")
    rows, cols = np.meshgrid(np.arange(400), np.arange(200), indexing="ij")
    np.testing.assert_array_equal(out[..., 0], rows)
    np.testing.assert_array_equal(out[..., 1], cols)


def test_to_grid_sample_agrees_with_torch_bilinear_between_centres():
    # Bilinear interpolation of the index field is exact between cell centres, so sampling
    # at arbitrary interior points must return the continuous (row, col) of metric_to_grid.
    g = BevGrid(front=6.0, rear=3.0, left=2.0, right=4.0, resolution=0.3)
    tensor = index_tensor(g)
    rng = np.random.default_rng(2)
    h, w = g.shape
    rc = rng.uniform([0.0, 0.0], [h - 1.0, w - 1.0], size=(500, 2))
    xy = g.grid_to_metric(rc)
    out = sample(tensor, g.to_grid_sample(xy))
    np.testing.assert_allclose(out, g.metric_to_grid(xy), atol=1e-9)


def test_to_grid_sample_non_square_cells_count():
    # H != W and asymmetric range: a single mis-ordered axis would show up here.
    g = BevGrid(front=2.0, rear=1.0, left=0.5, right=1.5, resolution=0.5)
    assert g.shape == (6, 4)
    tensor = torch.arange(24, dtype=torch.float64).reshape(1, 1, 6, 4)
    # The cell in row 1, column 3 has value 1 * 4 + 3 = 7; its centre is x = 2 - 0.75, y = 0.5 - 1.75.
    out = sample(tensor, g.to_grid_sample(np.array([[1.25, -1.25]])), mode="nearest")
    assert out[0, 0] == 7.0


# --------------------------------------------------------------------------- frames and warping


def test_world_frame_round_trip():
    world_from_frame = Pose.planar(10.0, -3.0, 0.8)
    pts = np.random.default_rng(3).normal(size=(5, 2)) * 10
    local = world_to_frame(pts, world_from_frame)
    np.testing.assert_allclose(frame_to_world(local, world_from_frame), pts, atol=1e-12)
    # Hand value: the frame's origin is at (10, -3).
    origin = world_to_frame(np.array([10.0, -3.0]), world_from_frame)
    np.testing.assert_allclose(origin, [0.0, 0.0], atol=1e-12)


def test_warp_grid_identity():
    g = BevGrid(front=5.0, rear=5.0, left=3.0, right=3.0, resolution=0.5)
    pose = Pose.planar(100.0, 50.0, 0.4)
    coords, valid = warp_grid(g, pose, g, pose)
    assert coords.shape == (20, 12, 2) and valid.shape == (20, 12)
    np.testing.assert_allclose(coords, g.to_grid_sample(g.cell_centers()), atol=1e-9)
    assert valid.all()


def test_warp_grid_pure_forward_shift():
    # Same heading, ego 1 m ahead of the RSU grid origin (2 cells at 0.5 m):
    # ego cell (r, c) sits on RSU cell (r - 2, c); the first two ego rows lie past the RSU front edge.
    src = BevGrid(front=5.0, rear=5.0, left=3.0, right=3.0, resolution=0.5)
    dst = src
    world_from_src = Pose.planar(20.0, 7.0, np.pi / 3)
    world_from_dst = world_from_src @ Pose.planar(1.0, 0.0, 0.0)
    coords, valid = warp_grid(src, world_from_src, dst, world_from_dst)
    out = sample(index_tensor(src), coords, mode="nearest")
    h, w = dst.shape
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    assert not valid[:2].any()
    assert valid[2:].all()
    np.testing.assert_array_equal(out[2:, :, 0], rows[2:] - 2)
    np.testing.assert_array_equal(out[2:, :, 1], cols[2:])


def test_warp_grid_quarter_turn():
    # Ego at the RSU grid origin turned +90 deg: ego (x, y) is RSU (-y, x). Ego forward is RSU
    # left, so the ego's front row (x = 1.5) reads the single RSU column at y = 1.5 (col 2).
    src = BevGrid(front=4.0, rear=4.0, left=4.0, right=4.0, resolution=1.0)
    dst = BevGrid(front=2.0, rear=2.0, left=2.0, right=2.0, resolution=1.0)
    world_from_src = Pose.planar(-3.0, 9.0, 0.25)
    world_from_dst = world_from_src @ Pose.planar(0.0, 0.0, np.pi / 2)
    coords, valid = warp_grid(src, world_from_src, dst, world_from_dst)
    assert valid.all()
    out = sample(index_tensor(src), coords, mode="nearest")
    # ego cell (0, 0): centre (1.5, 1.5) -> RSU (-1.5, 1.5) -> RSU row 5, col 2.
    np.testing.assert_array_equal(out[0, 0], [5.0, 2.0])
    # ego cell (0, 3): centre (1.5, -1.5) -> RSU (1.5, 1.5) -> RSU row 2, col 2.
    np.testing.assert_array_equal(out[0, 3], [2.0, 2.0])
    # ego cell (3, 0): centre (-1.5, 1.5) -> RSU (-1.5, -1.5) -> RSU row 5, col 5.
    np.testing.assert_array_equal(out[3, 0], [5.0, 5.0])
    np.testing.assert_array_equal(out[0, :, 1], [2.0, 2.0, 2.0, 2.0])
    np.testing.assert_array_equal(out[0, :, 0], [5.0, 4.0, 3.0, 2.0])


def test_warp_grid_samples_the_right_world_location():
    # An RSU grid fixed in the world and an ego grid at a generic relative pose: every valid
    # ego cell must read the RSU cell that covers the same world point.
    src = BevGrid(front=20.0, rear=20.0, left=20.0, right=20.0, resolution=0.5)
    dst = BevGrid(front=15.0, rear=5.0, left=6.0, right=6.0, resolution=0.25)
    world_from_src = Pose.planar(250.0, -40.0, 0.7)
    world_from_dst = Pose.planar(262.0, -31.0, 2.1)
    coords, valid = warp_grid(src, world_from_src, dst, world_from_dst)
    assert coords.shape == dst.shape + (2,)
    assert 0 < valid.sum() < valid.size

    out = sample(index_tensor(src), coords)  # bilinear: continuous source (row, col)
    ego_world = world_from_dst.transform_points(dst.cell_centers())
    # Expected: continuous source index of the same world point.
    expected_rc = src.metric_to_grid(world_from_src.inverse().transform_points(ego_world))
    h, w = src.shape
    interior = (
        valid
        & (expected_rc[..., 0] >= 0)
        & (expected_rc[..., 0] <= h - 1)
        & (expected_rc[..., 1] >= 0)
        & (expected_rc[..., 1] <= w - 1)
    )
    assert interior.sum() > 100
    np.testing.assert_allclose(out[interior], expected_rc[interior], atol=1e-6)
    # And those source indices convert back to the ego cell's world position.
    back_world = world_from_src.transform_points(src.grid_to_metric(out[interior]))
    np.testing.assert_allclose(back_world, ego_world[interior], atol=1e-6)


def test_warp_grid_validity_mask_matches_source_range():
    src = BevGrid(front=10.0, rear=10.0, left=10.0, right=10.0, resolution=0.5)
    dst = BevGrid(front=10.0, rear=10.0, left=5.0, right=5.0, resolution=0.5)
    world_from_src = Pose.planar(0.0, 0.0, 0.0)
    world_from_dst = Pose.planar(8.0, 0.0, 0.5)
    coords, valid = warp_grid(src, world_from_src, dst, world_from_dst)
    centers_src = (world_from_src.inverse() @ world_from_dst).transform_points(dst.cell_centers())
    inside = (np.abs(centers_src[..., 0]) <= 10.0) & (np.abs(centers_src[..., 1]) <= 10.0)
    np.testing.assert_array_equal(valid, inside)
    assert valid.any() and not valid.all()
    # Invalid cells are exactly the ones whose coordinates leave [-1, 1].
    outside_coords = np.any(np.abs(coords) > 1.0, axis=-1)
    np.testing.assert_array_equal(outside_coords, ~valid)
    # Zero-padded bilinear sampling of a ones tensor reads at most half a cell's weight at
    # invalid cells (they lie outside the outer cell edge along at least one axis).
    ones = torch.ones((1, 1) + src.shape, dtype=torch.float64)
    read = sample(ones, coords)[..., 0]
    assert np.all(read[~valid] <= 0.5 + 1e-9)


def test_warp_grid_far_away_is_all_invalid():
    g = BevGrid(front=5.0, rear=5.0, left=5.0, right=5.0, resolution=1.0)
    coords, valid = warp_grid(g, Pose.planar(0.0, 0.0, 0.0), g, Pose.planar(500.0, 500.0, 1.0))
    assert not valid.any()
    assert np.all(np.any(np.abs(coords) > 1.0, axis=-1))
