"""Tests for shared.geometry.camera: projection, near-plane clipping, ground unprojection."""

from __future__ import annotations

import numpy as np
import pytest

from shared.geometry.camera import NEAR_PLANE_M, PinholeCamera, clip_polygon_near, clip_segment_near
from shared.geometry.pose import Pose, camera_from_body_mount

K_SIMPLE = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])


def simple_camera() -> PinholeCamera:
    """f = 100, principal point (50, 40), 100 x 80 pixels, camera frame == world frame."""
    return PinholeCamera(K_SIMPLE, Pose.identity(), 100, 80)


def mounted_camera(x=2.0, y=-1.0, z=1.5, yaw=0.3, pitch=0.15, roll=0.0) -> PinholeCamera:
    """A realistic forward-looking camera above the ground plane (z up), slightly pitched down."""
    mount = Pose.from_xyz_ypr(x, y, z, yaw, pitch, roll)
    return PinholeCamera.from_fov(1600, 900, 70.0, camera_from_body_mount(mount))


def level_camera(x: float, y: float, yaw: float) -> PinholeCamera:
    """Level camera 1.5 m above the ground, 1600 x 900, hfov 90 deg (f = 800, centre (800, 450))."""
    return PinholeCamera.from_fov(1600, 900, 90.0, camera_from_body_mount(Pose.from_xyz_ypr(x, y, 1.5, yaw)))


def pinhole(k: np.ndarray, p_cam: np.ndarray) -> np.ndarray:
    """Reference projection of camera-frame points with no near-plane test."""
    p_cam = np.asarray(p_cam, dtype=np.float64)
    return (p_cam @ k.T)[..., :2] / p_cam[..., 2:3]


# --------------------------------------------------------------------------- construction


def test_from_fov_intrinsics():
    cam = PinholeCamera.from_fov(200, 120, 90.0, Pose.identity())
    # tan(45 deg) = 1 -> f = width / 2.
    np.testing.assert_allclose(cam.intrinsics, [[100.0, 0.0, 100.0], [0.0, 100.0, 60.0], [0.0, 0.0, 1.0]])
    assert (cam.width, cam.height) == (200, 120)
    assert cam.problems() == []


def test_from_fov_edges_of_image_are_at_half_fov():
    cam = PinholeCamera.from_fov(640, 480, 60.0, Pose.identity())
    half = np.radians(30.0)
    uv, _ = cam.project(np.array([[np.tan(half), 0.0, 1.0], [-np.tan(half), 0.0, 1.0]]))
    np.testing.assert_allclose(uv[:, 0], [640.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(uv[:, 1], [240.0, 240.0], atol=1e-9)


def test_intrinsics_are_coerced():
    cam = PinholeCamera(K_SIMPLE.tolist(), Pose.identity(), 100, 80)
    assert isinstance(cam.intrinsics, np.ndarray) and cam.intrinsics.shape == (3, 3)


def test_center_world_and_world_from_camera():
    mount = Pose.from_xyz_ypr(3.0, 4.0, 5.0, 0.2, 0.1, 0.0)
    cam = PinholeCamera.from_fov(100, 100, 90.0, camera_from_body_mount(mount))
    np.testing.assert_allclose(cam.center_world, [3.0, 4.0, 5.0], atol=1e-12)
    round_trip = cam.world_from_camera @ cam.camera_from_world
    np.testing.assert_allclose(round_trip.as_matrix(), np.eye(4), atol=1e-12)


# --------------------------------------------------------------------------- project


def test_project_hand_values():
    cam = simple_camera()
    uv, vis = cam.project(np.array([[1.0, 0.5, 2.0], [0.0, 0.0, 5.0], [-0.2, -0.3, 1.0]]))
    # u = 100 * x / z + 50, v = 100 * y / z + 40.
    np.testing.assert_allclose(uv, [[100.0, 65.0], [50.0, 40.0], [30.0, 10.0]])
    assert vis.tolist() == [False, True, True]  # u = 100 is at the right edge, outside [0, 100).


def test_project_with_translated_extrinsic():
    # The camera sits at world (1, 2, -3): camera_from_world subtracts it.
    cam = PinholeCamera(K_SIMPLE, Pose(np.eye(3), [-1.0, -2.0, 3.0]), 100, 80)
    uv, vis = cam.project(np.array([1.2, 2.1, -2.0]))  # camera frame (0.2, 0.1, 1.0)
    np.testing.assert_allclose(uv, [70.0, 50.0])
    assert bool(vis)


def test_project_with_mounted_camera_matches_manual_pipeline():
    cam = mounted_camera()
    rng = np.random.default_rng(0)
    pts = rng.uniform([5.0, -5.0, 0.0], [30.0, 10.0, 2.0], size=(20, 3))
    uv, _ = cam.project(pts)
    p_cam = pts @ cam.camera_from_world.rotation.T + cam.camera_from_world.translation
    np.testing.assert_allclose(uv, pinhole(cam.intrinsics, p_cam), rtol=1e-10)


def test_visibility_mask_edges_and_behind():
    cam = simple_camera()
    pts = np.array(
        [
            [0.0, 0.0, 1.0],  # centre: visible
            [-0.5, -0.4, 1.0],  # u = 0, v = 0: top-left pixel corner, inside
            [0.49, 0.39, 1.0],  # u = 99, v = 79: inside
            [0.5, 0.0, 1.0],  # u = 100: outside (right)
            [0.0, 0.4, 1.0],  # v = 80: outside (bottom)
            [-0.6, 0.0, 1.0],  # u = -10: outside (left)
            [0.0, 0.0, -1.0],  # behind
            [0.0, 0.0, NEAR_PLANE_M],  # exactly on the near plane: not in front
            [0.0, 0.0, 0.5 * NEAR_PLANE_M],  # in front of the centre but closer than near
        ]
    )
    uv, vis = cam.project(pts)
    assert vis.tolist() == [True, True, True, False, False, False, False, False, False]
    assert np.all(np.isnan(uv[6:]))
    assert np.all(np.isfinite(uv[:6]))


def test_behind_point_does_not_wrap_into_image():
    # Naively, (-0.1, -0.1, -1) divides to (60, 50), which is inside the image. It must not be visible.
    cam = simple_camera()
    uv, vis = cam.project(np.array([-0.1, -0.1, -1.0]))
    assert not bool(vis)
    assert np.all(np.isnan(uv))


def test_project_keeps_batch_shape():
    cam = mounted_camera()
    pts = np.random.default_rng(1).uniform(0, 10, size=(3, 4, 3))
    uv, vis = cam.project(pts)
    assert uv.shape == (3, 4, 2) and vis.shape == (3, 4)


def test_project_camera_points_in_front_flag():
    cam = simple_camera()
    uv, in_front = cam.project_camera_points(np.array([[5.0, 5.0, 1.0], [0.0, 0.0, -2.0]]))
    # In front but far outside the image: in_front is True, the pixel is still computed.
    assert in_front.tolist() == [True, False]
    np.testing.assert_allclose(uv[0], [550.0, 540.0])
    assert np.all(np.isnan(uv[1]))


# --------------------------------------------------------------------------- near-plane clipping


def test_clip_segment_near_cases():
    a, b = np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 3.0])
    out = clip_segment_near(a, b)
    assert out is not None
    np.testing.assert_array_equal(out[0], a)
    np.testing.assert_array_equal(out[1], b)
    assert clip_segment_near(np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0])) is None
    # Crossing: cut lands on z = near, on the segment, and the in-front end is kept.
    a, b = np.array([2.0, 0.0, 2.1]), np.array([0.0, 1.0, -1.9])
    cut_a, cut_b = clip_segment_near(a, b)
    np.testing.assert_array_equal(cut_a, a)
    assert cut_b[2] == pytest.approx(NEAR_PLANE_M)
    s = (2.1 - NEAR_PLANE_M) / 4.0
    np.testing.assert_allclose(cut_b, a + s * (b - a))
    # Reversed direction cuts the start instead.
    cut_a, cut_b = clip_segment_near(b, a)
    np.testing.assert_array_equal(cut_b, a)
    assert cut_a[2] == pytest.approx(NEAR_PLANE_M)


def test_project_polyline_fully_in_front_is_plain_projection():
    cam = simple_camera()
    pts = np.array([[-1.0, 0.0, 2.0], [0.0, 0.5, 4.0], [1.0, 0.0, 2.0]])
    pieces = cam.project_polyline(pts)
    assert len(pieces) == 1
    np.testing.assert_allclose(pieces[0], [[0.0, 40.0], [50.0, 52.5], [100.0, 40.0]])


def test_project_polyline_behind_camera_is_cut_at_near_plane():
    cam = simple_camera()
    # Goes from 2 m in front to 2 m behind along a line parallel to the optical axis.
    pieces = cam.project_polyline(np.array([[1.0, 0.5, 2.0], [1.0, 0.5, -2.0]]))
    assert len(pieces) == 1
    piece = pieces[0]
    assert piece.shape == (2, 2)
    assert np.all(np.isfinite(piece)), "the cut point on the near plane must project, not be NaN"
    # Start: (100, 65). Cut at z = 0.1: u = 100 * 1 / 0.1 + 50, v = 100 * 0.5 / 0.1 + 40.
    np.testing.assert_allclose(piece, [[100.0, 65.0], [1050.0, 540.0]], rtol=1e-9)
    # A naive projection of the behind vertex would wrap to (0, 15), on the wrong side.
    assert piece[-1, 0] > piece[0, 0]


def test_project_polyline_front_behind_front_splits_in_two():
    cam = simple_camera()
    pts = np.array([[-1.0, 0.0, 2.0], [0.0, 0.0, -2.0], [1.0, 0.0, 2.0]])
    pieces = cam.project_polyline(pts)
    assert len(pieces) == 2
    # Segment 1: z = 2 - 4 s = 0.1 -> s = 0.475, x = -0.525 -> u = -475.
    # Segment 2: z = -2 + 4 s = 0.1 -> s = 0.525, x = 0.525 -> u = 575.
    np.testing.assert_allclose(pieces[0], [[0.0, 40.0], [-475.0, 40.0]], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(pieces[1], [[575.0, 40.0], [100.0, 40.0]], rtol=1e-9, atol=1e-9)


def test_project_polyline_entering_from_behind():
    cam = simple_camera()
    pieces = cam.project_polyline(np.array([[0.2, 0.1, -3.0], [0.2, 0.1, 1.0], [0.4, 0.1, 2.0]]))
    assert len(pieces) == 1
    # Cut at z = 0.1 on the first segment (x, y constant): (0.2, 0.1, 0.1) -> (250, 140).
    np.testing.assert_allclose(pieces[0], [[250.0, 140.0], [70.0, 50.0], [70.0, 45.0]], rtol=1e-9)


def test_project_polyline_near_plane_cut_never_nan():
    # The cut point sits on z = near only up to rounding; here it comes out a hair below
    # NEAR_PLANE_M, which a strict in-front test would turn into a NaN pixel.
    cam = simple_camera()
    a, b = np.array([0.1, 0.2, 0.7]), np.array([0.3, 0.1, -0.9])
    pieces = cam.project_polyline(np.array([a, b]))
    assert len(pieces) == 1
    assert np.all(np.isfinite(pieces[0]))
    s = (0.7 - NEAR_PLANE_M) / 1.6
    cut = a + s * (b - a)
    np.testing.assert_allclose(pieces[0], [pinhole(K_SIMPLE, a), pinhole(K_SIMPLE, cut)], rtol=1e-9)


def test_project_polyline_and_polygon_random_crossings_are_finite():
    cam = simple_camera()
    rng = np.random.default_rng(7)
    for _ in range(200):
        front = rng.uniform([-2.0, -2.0, 0.2], [2.0, 2.0, 5.0])
        back = rng.uniform([-2.0, -2.0, -5.0], [2.0, 2.0, 0.0])
        pieces = cam.project_polyline(np.array([front, back, front + [1.0, 0.0, 0.0]]))
        assert len(pieces) == 2
        assert all(np.all(np.isfinite(p)) and len(p) == 2 for p in pieces)
        uv = cam.project_polygon(np.array([front, back, back + [0.5, 0.5, 0.0]]))
        assert uv is not None and np.all(np.isfinite(uv))


def test_project_polyline_fully_behind_is_empty():
    cam = simple_camera()
    assert cam.project_polyline(np.array([[0.0, 0.0, -1.0], [1.0, 1.0, -5.0], [0.0, 2.0, 0.05]])) == []


def test_project_polyline_closed_ring():
    cam = simple_camera()
    square = np.array([[-0.1, -0.1, 1.0], [0.1, -0.1, 1.0], [0.1, 0.1, 1.0], [-0.1, 0.1, 1.0]])
    open_pieces = cam.project_polyline(square)
    closed_pieces = cam.project_polyline(square, closed=True)
    assert len(open_pieces) == 1 and len(open_pieces[0]) == 4
    assert len(closed_pieces) == 1 and len(closed_pieces[0]) == 5
    np.testing.assert_allclose(closed_pieces[0][0], closed_pieces[0][-1])
    np.testing.assert_allclose(closed_pieces[0][:4], [[40.0, 30.0], [60.0, 30.0], [60.0, 50.0], [40.0, 50.0]])


def test_project_polyline_world_ground_line_passing_under_camera():
    # Camera at 1.5 m looking along world +x (level). A lane line from 20 m ahead to 20 m behind
    # must end where it crosses the near plane (world x = camera x + 0.1), not wrap around.
    cam = level_camera(0.0, 0.0, 0.0)
    pieces = cam.project_polyline(np.array([[20.0, 1.0, 0.0], [-20.0, 1.0, 0.0]]))
    assert len(pieces) == 1
    piece = pieces[0]
    assert np.all(np.isfinite(piece))
    expected_start = pinhole(cam.intrinsics, cam.to_camera(np.array([20.0, 1.0, 0.0])))
    expected_cut = pinhole(cam.intrinsics, cam.to_camera(np.array([NEAR_PLANE_M, 1.0, 0.0])))
    np.testing.assert_allclose(piece[0], expected_start, rtol=1e-9)
    np.testing.assert_allclose(piece[-1], expected_cut, rtol=1e-6)
    # Below the horizon throughout (ground in front of a level camera): v > cy.
    assert np.all(piece[:, 1] > 450.0)


def test_clip_polygon_near_hand_case():
    poly = np.array([[-1.0, 1.0, -1.0], [1.0, 1.0, -1.0], [1.0, 1.0, 3.0], [-1.0, 1.0, 3.0]])
    out = clip_polygon_near(poly)
    assert out is not None and out.shape == (4, 3)
    np.testing.assert_allclose(out[:, 2].min(), NEAR_PLANE_M)
    assert np.all(out[:, 2] >= NEAR_PLANE_M - 1e-12)
    assert clip_polygon_near(poly - [0.0, 0.0, 10.0]) is None


def test_project_polygon_crossing_near_plane():
    cam = simple_camera()
    poly = np.array([[-1.0, 1.0, -1.0], [1.0, 1.0, -1.0], [1.0, 1.0, 3.0], [-1.0, 1.0, 3.0]])
    uv = cam.project_polygon(poly)
    assert uv is not None
    assert np.all(np.isfinite(uv)), "near-plane cut vertices must project"
    expected = {
        (1050.0, 1040.0),  # (1, 1, 0.1)
        (83.333, 73.333),  # (1, 1, 3)
        (16.667, 73.333),  # (-1, 1, 3)
        (-950.0, 1040.0),  # (-1, 1, 0.1)
    }
    got = {tuple(np.round(p, 3)) for p in uv}
    assert got == expected


def test_project_polygon_in_front_and_behind():
    cam = simple_camera()
    tri = np.array([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.1, 1.0]])
    np.testing.assert_allclose(cam.project_polygon(tri), [[50.0, 40.0], [60.0, 40.0], [50.0, 50.0]])
    assert cam.project_polygon(tri * [1.0, 1.0, -1.0]) is None
