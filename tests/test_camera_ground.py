"""Tests for shared.geometry.camera: pixel rays, unprojection to the ground, the ground
homography, calibration problems and serialization."""

from __future__ import annotations

import numpy as np
import pytest

from shared.geometry.camera import PinholeCamera
from shared.geometry.pose import Pose, camera_from_body_mount
from tests.test_camera import K_SIMPLE, level_camera, mounted_camera, simple_camera

# --------------------------------------------------------------------------- unprojection


def test_pixel_rays_are_unit_and_principal_ray_is_forward():
    cam = mounted_camera(yaw=0.0, pitch=0.0)
    rays = cam.pixel_rays_world(np.array([[800.0, 450.0], [0.0, 0.0], [1599.0, 899.0]]))
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0)
    np.testing.assert_allclose(rays[0], [1.0, 0.0, 0.0], atol=1e-12)
    # Top-left pixel looks left (+y) and up (+z).
    assert rays[1, 1] > 0 and rays[1, 2] > 0


def test_unproject_hand_value():
    # Level camera at 1.5 m; with f = 800 a pixel 100 rows below the centre looks down by
    # atan(100 / 800), hitting the ground at 1.5 * 800 / 100 = 12 m ahead.
    cam = level_camera(0.0, 0.0, 0.0)
    pts, hit = cam.unproject_to_ground(np.array([800.0, 550.0]))
    assert bool(hit)
    np.testing.assert_allclose(pts, [12.0, 0.0, 0.0], atol=1e-9)


def test_project_unproject_round_trip():
    cam = mounted_camera()
    rng = np.random.default_rng(2)
    # Ground points in front of the camera, expressed in its body frame, then moved to the world.
    world_from_body = Pose.from_xyz_ypr(2.0, -1.0, 1.5, 0.3, 0.15)
    body = np.column_stack([rng.uniform(4.0, 40.0, 50), rng.uniform(-8.0, 8.0, 50), np.full(50, -1.5)])
    ground = world_from_body.transform_points(body)
    ground[:, 2] = 0.0
    uv, vis = cam.project(ground)
    assert vis.sum() > 10
    back, hit = cam.unproject_to_ground(uv[vis])
    assert np.all(hit)
    np.testing.assert_allclose(back, ground[vis], atol=1e-8)


def test_unproject_project_round_trip_from_pixels():
    cam = mounted_camera()
    uu, vv = np.meshgrid(np.linspace(0, 1599, 9), np.linspace(500, 899, 5))
    uv = np.stack([uu, vv], axis=-1)
    pts, hit = cam.unproject_to_ground(uv)
    assert pts.shape == (5, 9, 3) and hit.shape == (5, 9)
    assert np.all(hit)
    np.testing.assert_allclose(pts[..., 2], 0.0, atol=1e-9)
    uv2, _ = cam.project(pts)
    np.testing.assert_allclose(uv2, uv, atol=1e-6)


def test_unproject_with_nonzero_ground_height():
    cam = mounted_camera()
    pt = np.array([15.0, 2.0, 0.4])
    uv, vis = cam.project(pt)
    assert bool(vis)
    back, hit = cam.unproject_to_ground(uv, ground_z=0.4)
    assert bool(hit)
    np.testing.assert_allclose(back, pt, atol=1e-8)


def test_above_horizon_pixels_do_not_hit():
    # Level camera: the horizon is the row v = cy; rows above it (smaller v) look at the sky.
    cam = level_camera(5.0, 5.0, 1.0)
    uv = np.array([[800.0, 100.0], [0.0, 0.0], [1599.0, 449.0], [800.0, 450.0], [800.0, 451.0]])
    pts, hit = cam.unproject_to_ground(uv)
    assert hit.tolist() == [False, False, False, False, True]
    assert np.all(np.isnan(pts[:4]))
    assert np.all(np.isfinite(pts[4]))


def test_pitched_up_camera_sees_ground_only_low_in_image():
    # Pitched 20 deg up (negative pitch): the optical axis looks at the sky.
    cam = mounted_camera(pitch=-np.radians(20))
    _, hit = cam.unproject_to_ground(np.array([[800.0, 450.0], [800.0, 899.0]]))
    assert hit.tolist() == [False, True]


def test_camera_below_ground_plane_looking_down_misses():
    # A ray pointing down from below z = 0 meets the plane behind the camera: no hit.
    cam = PinholeCamera.from_fov(
        100, 100, 90.0, camera_from_body_mount(Pose.from_xyz_ypr(0.0, 0.0, -1.0, 0.0, np.pi / 2))
    )
    _, hit = cam.unproject_to_ground(np.array([50.0, 50.0]))
    assert not bool(hit)


# --------------------------------------------------------------------------- homography


def test_ground_homography_matches_project():
    cam = mounted_camera()
    h = cam.ground_homography()
    assert h.shape == (3, 3)
    rng = np.random.default_rng(3)
    world_from_body = Pose.from_xyz_ypr(2.0, -1.0, 1.5, 0.3, 0.15)
    body = np.column_stack([rng.uniform(3.0, 50.0, 30), rng.uniform(-10.0, 10.0, 30), np.full(30, -1.5)])
    xy = world_from_body.transform_points(body)[:, :2]
    homog = np.column_stack([xy, np.ones(len(xy))]) @ h.T
    uv_h = homog[:, :2] / homog[:, 2:3]
    uv_p, _ = cam.project(np.column_stack([xy, np.zeros(len(xy))]))
    np.testing.assert_allclose(uv_h, uv_p, rtol=1e-10)


def test_ground_homography_inverse_matches_unproject():
    cam = mounted_camera()
    h_inv = np.linalg.inv(cam.ground_homography())
    uv = np.array([[100.0, 700.0], [800.0, 600.0], [1500.0, 850.0]])
    g = np.column_stack([uv, np.ones(3)]) @ h_inv.T
    xy = g[:, :2] / g[:, 2:3]
    pts, hit = cam.unproject_to_ground(uv)
    assert np.all(hit)
    np.testing.assert_allclose(xy, pts[:, :2], atol=1e-8)


# --------------------------------------------------------------------------- problems()


def test_problems_empty_for_good_calibration():
    assert simple_camera().problems() == []
    assert mounted_camera().problems() == []


def test_problems_negative_focal():
    k = K_SIMPLE.copy()
    k[0, 0] = -100.0
    probs = PinholeCamera(k, Pose.identity(), 100, 80).problems()
    assert len(probs) == 1 and "focal" in probs[0]
    for idx in [(0, 0), (1, 1)]:
        k = K_SIMPLE.copy()
        k[idx] = 0.0
        assert any("focal" in p for p in PinholeCamera(k, Pose.identity(), 100, 80).problems())


def test_problems_non_orthonormal_rotation():
    bad = Pose(np.diag([1.0, 2.0, 1.0]), np.zeros(3))
    probs = PinholeCamera(K_SIMPLE, bad, 100, 80).problems()
    assert len(probs) == 1 and "rotation" in probs[0]


def test_problems_reflection():
    bad = Pose(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    assert any("rotation" in p for p in PinholeCamera(K_SIMPLE, bad, 100, 80).problems())


@pytest.mark.parametrize("size", [(0, 80), (100, 0), (-5, 80), (0, 0)])
def test_problems_non_positive_size(size):
    probs = PinholeCamera(K_SIMPLE, Pose.identity(), *size).problems()
    assert len(probs) == 1 and "size" in probs[0]


def test_problems_non_finite_intrinsics():
    k = K_SIMPLE.copy()
    k[0, 2] = np.nan
    probs = PinholeCamera(k, Pose.identity(), 100, 80).problems()
    assert any("non-finite" in p for p in probs)


def test_problems_bad_intrinsics_structure():
    k = K_SIMPLE.copy()
    k[2] = [0.0, 0.0, 2.0]
    assert any("triangular" in p for p in PinholeCamera(k, Pose.identity(), 100, 80).problems())
    k = K_SIMPLE.copy()
    k[1, 0] = 3.0
    assert any("triangular" in p for p in PinholeCamera(k, Pose.identity(), 100, 80).problems())


def test_problems_reports_several_at_once():
    k = K_SIMPLE.copy()
    k[0, 0] = -1.0
    probs = PinholeCamera(k, Pose(2 * np.eye(3), np.zeros(3)), 0, 80).problems()
    assert len(probs) == 3


def test_to_dict_round_trip():
    cam = mounted_camera()
    d = cam.to_dict()
    extr = d["camera_from_world"]
    extrinsic = Pose(extr["rotation"], extr["translation"])
    back = PinholeCamera(d["intrinsics"], extrinsic, d["width"], d["height"])
    pt = np.array([10.0, 1.0, 0.0])
    np.testing.assert_allclose(back.project(pt)[0], cam.project(pt)[0])
