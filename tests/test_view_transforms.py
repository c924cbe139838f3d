"""Tests for the perspective-view -> BEV transforms: IPM (shared.model.ipm) and LSS (shared.model.lss)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from shared.geometry import BevGrid, PinholeCamera, Pose
from shared.geometry.pose import camera_from_body_mount
from shared.model.ipm import IPMTransform
from shared.model.lss import LSSTransform

# 1 m cells with centres on integers: (10, 2) is the centre of cell (row 10, col 8)
GRID = BevGrid(front=20.5, rear=0.5, left=10.5, right=9.5, resolution=1.0)
IMAGE_HW = (96, 160)
STRIDE = 4
FEAT_HW = (IMAGE_HW[0] // STRIDE, IMAGE_HW[1] // STRIDE)
CHANNELS = 8
TARGET_XY = np.array([10.0, 2.0])


def pole_camera(x: float = 0.0, y: float = 0.0, height: float = 8.0, look_at=(10.0, 0.0)) -> PinholeCamera:
    """A roadside-style camera `height` m up at (x, y), pitched down at the ground point look_at.

    The grid frame is the world frame, so camera_from_world is cam_from_grid.
    """
    dx, dy = look_at[0] - x, look_at[1] - y
    body = Pose.from_xyz_ypr(
        x, y, height, yaw=float(np.arctan2(dy, dx)), pitch=float(np.arctan2(height, np.hypot(dx, dy)))
    )
    return PinholeCamera.from_fov(IMAGE_HW[1], IMAGE_HW[0], 70.0, camera_from_body_mount(body))


def calib(*cameras: PinholeCamera) -> tuple[torch.Tensor, torch.Tensor]:
    """-> intrinsics (1, N, 3, 3), cam_from_grid (1, N, 4, 4) float32."""
    k = torch.tensor(np.stack([c.intrinsics for c in cameras]), dtype=torch.float32)[None]
    pose = torch.tensor(np.stack([c.camera_from_world.as_matrix() for c in cameras]), dtype=torch.float32)[
        None
    ]
    return k, pose


def target_cell() -> tuple[int, int]:
    rc = np.rint(GRID.metric_to_grid(TARGET_XY)).astype(int)
    return int(rc[0]), int(rc[1])


def make(kind: str) -> nn.Module:
    cls = IPMTransform if kind == "ipm" else LSSTransform
    return cls(CHANNELS, GRID, IMAGE_HW, STRIDE)


def argmax_cell(bev: torch.Tensor) -> tuple[int, int]:
    """(Hb, Wb) -> (row, col) of the maximum."""
    flat = int(bev.flatten().argmax())
    return flat // bev.shape[1], flat % bev.shape[1]


# --------------------------------------------------------------------------- common interface


@pytest.mark.parametrize("kind", ["ipm", "lss"])
def test_output_shape_and_buffer(kind: str):
    torch.manual_seed(0)
    model = make(kind)
    k, pose = calib(pole_camera(), pole_camera(x=20.0, look_at=(8.0, 0.0)))
    k, pose = k.expand(2, -1, -1, -1), pose.expand(2, -1, -1, -1)
    feats = torch.randn(2, 2, CHANNELS, *FEAT_HW)
    out = model(feats, k, pose, torch.ones(2, 2, dtype=torch.bool))
    assert out.shape == (2, CHANNELS, *GRID.shape)
    assert torch.isfinite(out).all()
    assert model.cell_centers.shape == (*GRID.shape, 2)
    assert "cell_centers" in dict(model.named_buffers())


@pytest.mark.parametrize("kind", ["ipm", "lss"])
def test_padding_cameras_contribute_nothing(kind: str):
    torch.manual_seed(1)
    model = make(kind).eval()
    real, extra = pole_camera(), pole_camera(x=20.0, y=-5.0, look_at=(8.0, 2.0))
    feats = torch.randn(1, 2, CHANNELS, *FEAT_HW)
    k, pose = calib(real, extra)
    mask = torch.tensor([[True, False]])
    # garbage calibration on the padding camera must not matter either
    k_bad, pose_bad = k.clone(), pose.clone()
    k_bad[0, 1], pose_bad[0, 1] = float("nan"), 0.0
    feats_bad = feats.clone()
    feats_bad[0, 1] = float("nan")
    with torch.no_grad():
        alone = model(feats[:, :1], k[:, :1], pose[:, :1], mask[:, :1])
        padded = model(feats, k, pose, mask)
        garbage = model(feats_bad, k_bad, pose_bad, mask)
        both = model(feats, k, pose, torch.ones(1, 2, dtype=torch.bool))
    torch.testing.assert_close(padded, alone)
    torch.testing.assert_close(garbage, alone)
    assert not torch.allclose(both, alone)  # the second camera does see the grid


@pytest.mark.parametrize("kind", ["ipm", "lss"])
def test_gradients_reach_features_of_real_cameras_only(kind: str):
    torch.manual_seed(2)
    model = make(kind).train()
    k, pose = calib(pole_camera(), pole_camera(x=20.0, look_at=(8.0, 0.0)))
    feats = torch.randn(1, 2, CHANNELS, *FEAT_HW, requires_grad=True)
    out = model(feats, k, pose, torch.tensor([[True, False]]))
    (out * torch.randn_like(out)).sum().backward()
    assert feats.grad is not None and torch.isfinite(feats.grad).all()
    assert feats.grad[0, 0].abs().sum() > 0
    assert feats.grad[0, 1].abs().sum() == 0
    assert all(p.grad is not None for p in model.parameters())


@pytest.mark.parametrize("kind", ["ipm", "lss"])
def test_batch_items_are_independent(kind: str):
    torch.manual_seed(3)
    model = make(kind).eval()
    k0, p0 = calib(pole_camera(), pole_camera(x=20.0, look_at=(8.0, 0.0)))
    k1, p1 = calib(pole_camera(y=-8.0, height=6.0, look_at=(12.0, 3.0)), pole_camera())
    feats = torch.randn(2, 2, CHANNELS, *FEAT_HW)
    mask = torch.tensor([[True, True], [True, False]])
    with torch.no_grad():
        batched = model(feats, torch.cat([k0, k1]), torch.cat([p0, p1]), mask)
        first = model(feats[:1], k0, p0, mask[:1])
        second = model(feats[1:], k1, p1, mask[1:])
    torch.testing.assert_close(batched[:1], first)
    torch.testing.assert_close(batched[1:], second)
    assert not torch.allclose(first, second)


# --------------------------------------------------------------------------- IPM


def gaussian_blob(center_uv: np.ndarray, sigma: float = 1.5) -> torch.Tensor:
    """(Hf, Wf) blob peaking at input pixel center_uv (feature pixel (i, j) sits at ((j+.5)s, (i+.5)s))."""
    fu, fv = center_uv / STRIDE - 0.5
    jj, ii = np.meshgrid(np.arange(FEAT_HW[1]), np.arange(FEAT_HW[0]))
    return torch.tensor(np.exp(-((jj - fu) ** 2 + (ii - fv) ** 2) / (2 * sigma**2)), dtype=torch.float32)


def test_ipm_blob_at_projected_ground_point_peaks_in_its_cell():
    cam = pole_camera()
    uv, visible = cam.project(np.array([*TARGET_XY, 0.0]))
    assert visible
    feats = torch.zeros(1, 1, CHANNELS, *FEAT_HW)
    feats[0, 0, 0] = gaussian_blob(uv)
    k, pose = calib(cam)
    bev = IPMTransform(CHANNELS, GRID, IMAGE_HW, STRIDE).sample(
        feats, k, pose, torch.ones(1, 1, dtype=torch.bool)
    )
    assert argmax_cell(bev[0, 0]) == target_cell()
    assert bev[0, 0].max() > 0.9
    assert bev[0, 1:].abs().max() == 0


def test_ipm_unseen_cells_are_zero_and_seen_cells_average():
    cam = pole_camera()  # 8 m up at the origin: the ground right below is out of view
    k, pose = calib(cam, cam)
    feats = torch.rand(1, 2, CHANNELS, *FEAT_HW) + 0.5
    model = IPMTransform(CHANNELS, GRID, IMAGE_HW, STRIDE)
    one = torch.tensor([[True, False]])
    bev = model.sample(feats[:, :1], k[:, :1], pose[:, :1], one[:, :1])
    _, visible = cam.project(np.concatenate([GRID.cell_centers(), np.zeros((*GRID.shape, 1))], axis=-1))
    seen = torch.tensor(visible)
    assert (~seen).any() and seen.any()
    assert (bev[0][:, ~seen] == 0).all()
    assert (bev[0][:, seen] > 0).all()
    # the same camera twice with the same features: the mean equals one camera
    twice = model.sample(feats[:, :1].expand(-1, 2, -1, -1, -1), k, pose, torch.ones(1, 2, dtype=torch.bool))
    torch.testing.assert_close(twice, bev)


def test_ipm_heights_are_averaged():
    cam = pole_camera()
    k, pose = calib(cam)
    feats = torch.rand(1, 1, CHANNELS, *FEAT_HW)
    mask = torch.ones(1, 1, dtype=torch.bool)
    ground = IPMTransform(CHANNELS, GRID, IMAGE_HW, STRIDE).sample(feats, k, pose, mask)
    doubled = IPMTransform(CHANNELS, GRID, IMAGE_HW, STRIDE, heights=(0.0, 0.0)).sample(feats, k, pose, mask)
    lifted = IPMTransform(CHANNELS, GRID, IMAGE_HW, STRIDE, heights=(0.0, 1.0)).sample(feats, k, pose, mask)
    torch.testing.assert_close(doubled, ground)
    assert not torch.allclose(lifted, ground)


# --------------------------------------------------------------------------- LSS


def test_lss_frustum_cells_match_numpy_reference():
    cam = pole_camera(y=-3.0, look_at=(9.0, 1.0))
    model = LSSTransform(CHANNELS, GRID, IMAGE_HW, STRIDE, depth_range=(1.0, 30.0), depth_bins=24)
    k, pose = calib(cam)
    cell, valid = model.frustum_cells(k, pose, torch.ones(1, 1, dtype=torch.bool), FEAT_HW)
    assert cell.shape == valid.shape == (1, 1, 24, *FEAT_HW)

    # reference: unit rays from PinholeCamera, scaled so that the camera z-depth is each bin
    jj, ii = np.meshgrid(np.arange(FEAT_HW[1]), np.arange(FEAT_HW[0]))
    uv = np.stack([(jj + 0.5) * STRIDE, (ii + 0.5) * STRIDE], axis=-1)
    rays = cam.pixel_rays_world(uv)  # (Hf, Wf, 3)
    axis = cam.world_from_camera.rotation[:, 2]
    depths = np.linspace(1.0, 30.0, 24)
    pts = cam.center_world + rays[None] * (depths[:, None, None, None] / (rays @ axis)[None, ..., None])
    rc = np.stack(
        [(GRID.front - pts[..., 0]) / GRID.resolution, (GRID.left - pts[..., 1]) / GRID.resolution], -1
    )
    rows, cols = np.floor(rc[..., 0]), np.floor(rc[..., 1])
    hb, wb = GRID.shape
    z = pts[..., 2]
    ref_valid = (rows >= 0) & (rows < hb) & (cols >= 0) & (cols < wb) & (z >= -2.0) & (z <= 4.0)
    # float32 vs float64 may disagree only within a hair of a cell edge or a height limit
    edge = np.minimum(np.abs(rc - np.rint(rc)).min(axis=-1), np.minimum(np.abs(z + 2.0), np.abs(z - 4.0)))
    clear = edge > 1e-3
    got_valid = valid[0, 0].numpy()
    np.testing.assert_array_equal(got_valid[clear], ref_valid[clear])
    both = clear & ref_valid
    assert both.sum() > 1000  # the camera does see much of the grid
    np.testing.assert_array_equal(cell[0, 0].numpy()[both], (rows * wb + cols).astype(int)[both])
    assert (z[ref_valid & clear] <= 4.0).all() and (z > 4.0).any()  # points near the camera are dropped


def test_lss_forced_depth_lands_in_the_ground_points_cell():
    cam = pole_camera()
    uv, visible = cam.project(np.array([*TARGET_XY, 0.0]))
    assert visible
    # the feature pixel the ground point falls in, and where its ray meets the ground
    j, i = (uv // STRIDE).astype(int)
    ground, hit = cam.unproject_to_ground(np.array([(j + 0.5) * STRIDE, (i + 0.5) * STRIDE]))
    assert hit
    depth = float(cam.to_camera(ground)[2])
    bins, t = 48, 20
    step = (depth - 1.0) / t  # bin t sits exactly at the ground point's depth
    model = LSSTransform(
        CHANNELS, GRID, IMAGE_HW, STRIDE, depth_range=(1.0, 1.0 + (bins - 1) * step), depth_bins=bins
    )
    with torch.no_grad():
        model.depth_net.weight.zero_()
        model.depth_net.bias.zero_()
        model.depth_net.bias[t] = 30.0  # every pixel: all mass in bin t
        model.depth_net.weight[bins:, :, 0, 0] = torch.eye(CHANNELS)  # context = the input features
    feats = torch.zeros(1, 1, CHANNELS, *FEAT_HW)
    feats[0, 0, 0, i, j] = 1.0
    k, pose = calib(cam)
    bev = model.lift_splat(feats, k, pose, torch.ones(1, 1, dtype=torch.bool))
    expected = tuple(int(v) for v in np.rint(GRID.metric_to_grid(ground[:2])))
    assert argmax_cell(bev[0, 0]) == expected
    assert abs(np.subtract(expected, target_cell())).max() <= 1  # half a feature pixel from (10, 2)
    torch.testing.assert_close(bev[0, 0].sum(), torch.tensor(1.0))
    torch.testing.assert_close(bev[0, 0][expected], torch.tensor(1.0))
    assert bev[0, 1:].abs().max() == 0


def test_lss_splat_sums_points_sharing_a_cell():
    model = LSSTransform(CHANNELS, GRID, IMAGE_HW, STRIDE, depth_bins=2)
    prob = torch.full((1, 1, 2, 1, 2), 0.5)
    context = torch.ones(1, 1, CHANNELS, 1, 2)
    cell = torch.tensor([3, 3, 3, 7]).view(1, 1, 2, 1, 2)
    valid = torch.tensor([True, True, True, False]).view(1, 1, 2, 1, 2)
    bev = model.splat(prob, context, cell, valid).flatten(2)
    assert bev[0, 0, 3] == 1.5 and bev[0, 0, 7] == 0 and bev.sum() == 1.5 * CHANNELS


def test_lss_rejects_bad_ranges():
    with pytest.raises(ValueError):
        LSSTransform(CHANNELS, GRID, IMAGE_HW, STRIDE, depth_range=(10.0, 1.0))
    with pytest.raises(ValueError):
        LSSTransform(CHANNELS, GRID, IMAGE_HW, STRIDE, z_range=(4.0, -2.0))
