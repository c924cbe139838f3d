"""Tests for shared.geometry.pose: SE(3) poses and the camera body mount."""

from __future__ import annotations

import numpy as np
import pytest

from shared.geometry.pose import OPTICAL_FROM_BODY, Pose, camera_from_body_mount


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def random_pose(rng: np.random.Generator) -> Pose:
    yaw, pitch, roll = rng.uniform(-np.pi, np.pi), rng.uniform(-1.2, 1.2), rng.uniform(-np.pi, np.pi)
    return Pose.from_xyz_ypr(*rng.uniform(-20, 20, size=3), yaw, pitch, roll)


# --------------------------------------------------------------------------- construction


def test_post_init_coerces_lists_to_float_arrays():
    p = Pose([[1, 0, 0], [0, 1, 0], [0, 0, 1]], [1, 2, 3])
    assert p.rotation.shape == (3, 3) and p.rotation.dtype == np.float64
    assert p.translation.shape == (3,) and p.translation.dtype == np.float64
    np.testing.assert_array_equal(p.translation, [1.0, 2.0, 3.0])


def test_identity_leaves_points_unchanged():
    pts = np.array([[1.0, -2.0, 3.5], [0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(Pose.identity().transform_points(pts), pts)
    assert Pose.identity().is_valid()


def test_from_matrix_as_matrix_round_trip():
    rng = np.random.default_rng(0)
    p = random_pose(rng)
    m = p.as_matrix()
    assert m.shape == (4, 4)
    np.testing.assert_array_equal(m[3], [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(m[:3, :3], p.rotation)
    np.testing.assert_allclose(m[:3, 3], p.translation)
    q = Pose.from_matrix(m)
    np.testing.assert_allclose(q.rotation, p.rotation)
    np.testing.assert_allclose(q.translation, p.translation)


def test_from_matrix_hand_values():
    m = np.array([[0.0, -1.0, 0.0, 5.0], [1.0, 0.0, 0.0, -2.0], [0.0, 0.0, 1.0, 0.5], [0.0, 0.0, 0.0, 1.0]])
    p = Pose.from_matrix(m)
    # (1, 0, 0) rotated by +90 deg about z is (0, 1, 0), then translated.
    np.testing.assert_allclose(p.transform_points([1.0, 0.0, 0.0]), [5.0, -1.0, 0.5])
    assert p.yaw == pytest.approx(np.pi / 2)


@pytest.mark.parametrize("shape", [(3, 3), (3, 4), (4, 3), (16,)])
def test_from_matrix_rejects_wrong_shape(shape):
    with pytest.raises(ValueError):
        Pose.from_matrix(np.zeros(shape))


def test_from_xyz_ypr_yaw_only():
    p = Pose.from_xyz_ypr(1.0, 2.0, 3.0, np.pi / 2)
    np.testing.assert_allclose(p.rotation, rot_z(np.pi / 2), atol=1e-12)
    np.testing.assert_allclose(p.translation, [1.0, 2.0, 3.0])
    # Forward (x) now points along world +y.
    np.testing.assert_allclose(p.transform_points([1.0, 0.0, 0.0]), [1.0, 3.0, 3.0], atol=1e-12)


def test_from_xyz_ypr_is_intrinsic_zyx():
    yaw, pitch, roll = 0.7, -0.3, 0.45
    p = Pose.from_xyz_ypr(0.0, 0.0, 0.0, yaw, pitch, roll)
    np.testing.assert_allclose(p.rotation, rot_z(yaw) @ rot_y(pitch) @ rot_x(roll), atol=1e-12)


def test_positive_pitch_tilts_nose_down():
    # z up: rotating +pitch about y turns the forward axis toward -z.
    p = Pose.from_xyz_ypr(0.0, 0.0, 0.0, 0.0, np.radians(30), 0.0)
    fwd = p.transform_points([1.0, 0.0, 0.0])
    np.testing.assert_allclose(fwd, [np.cos(np.radians(30)), 0.0, -0.5], atol=1e-12)


def test_planar_pose():
    p = Pose.planar(4.0, -1.0, np.radians(30))
    assert p.translation[2] == 0.0
    np.testing.assert_allclose(p.rotation, rot_z(np.radians(30)), atol=1e-12)
    assert p.yaw == pytest.approx(np.radians(30))
    assert p.is_valid()


@pytest.mark.parametrize("yaw", [0.0, 0.3, -1.0, np.pi / 2, -np.pi / 2, 3.0, -3.0])
def test_yaw_property_recovers_yaw(yaw):
    assert Pose.planar(0.0, 0.0, yaw).yaw == pytest.approx(yaw, abs=1e-12)


def test_yaw_wraps_to_minus_pi_pi():
    assert Pose.planar(0.0, 0.0, 2 * np.pi + 0.25).yaw == pytest.approx(0.25)
    assert Pose.planar(0.0, 0.0, np.pi + 0.25).yaw == pytest.approx(-np.pi + 0.25)


def test_yaw_ignores_pitch_and_roll():
    p = Pose.from_xyz_ypr(0.0, 0.0, 0.0, 1.1, 0.4, -0.2)
    assert p.yaw == pytest.approx(1.1)


# --------------------------------------------------------------------------- compose / inverse


def test_compose_hand_values():
    # b is 10 m along world x, turned 90 deg; c is 1 m ahead of b.
    world_from_b = Pose.planar(10.0, 0.0, np.pi / 2)
    b_from_c = Pose.planar(1.0, 0.0, 0.0)
    world_from_c = world_from_b @ b_from_c
    np.testing.assert_allclose(world_from_c.translation, [10.0, 1.0, 0.0], atol=1e-12)
    assert world_from_c.yaw == pytest.approx(np.pi / 2)


def test_compose_matches_sequential_application_and_matrix_product():
    rng = np.random.default_rng(1)
    a_from_b, b_from_c = random_pose(rng), random_pose(rng)
    pts = rng.normal(size=(7, 3)) * 5
    composed = a_from_b @ b_from_c
    np.testing.assert_allclose(
        composed.transform_points(pts), a_from_b.transform_points(b_from_c.transform_points(pts)), atol=1e-10
    )
    np.testing.assert_allclose(composed.as_matrix(), a_from_b.as_matrix() @ b_from_c.as_matrix(), atol=1e-10)


def test_compose_is_not_commutative():
    a, b = Pose.planar(1.0, 0.0, np.pi / 2), Pose.planar(0.0, 2.0, 0.0)
    assert not np.allclose((a @ b).translation, (b @ a).translation)


def test_compose_is_associative():
    rng = np.random.default_rng(2)
    a, b, c = random_pose(rng), random_pose(rng), random_pose(rng)
    np.testing.assert_allclose(((a @ b) @ c).as_matrix(), (a @ (b @ c)).as_matrix(), atol=1e-10)


def test_inverse_hand_values():
    p = Pose.planar(3.0, 4.0, np.pi / 2)
    inv = p.inverse()
    # The point (3, 4) is p's origin, so it maps to 0; (3, 5) is 1 m along p's x axis.
    np.testing.assert_allclose(inv.transform_points([3.0, 4.0, 0.0]), [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(inv.transform_points([3.0, 5.0, 0.0]), [1.0, 0.0, 0.0], atol=1e-12)


def test_inverse_composes_to_identity():
    rng = np.random.default_rng(3)
    for _ in range(5):
        p = random_pose(rng)
        np.testing.assert_allclose((p @ p.inverse()).as_matrix(), np.eye(4), atol=1e-10)
        np.testing.assert_allclose((p.inverse() @ p).as_matrix(), np.eye(4), atol=1e-10)
        np.testing.assert_allclose(p.inverse().as_matrix(), np.linalg.inv(p.as_matrix()), atol=1e-10)
        assert p.inverse().is_valid()


def test_inverse_round_trips_points():
    rng = np.random.default_rng(4)
    p = random_pose(rng)
    pts = rng.normal(size=(10, 3)) * 10
    np.testing.assert_allclose(p.inverse().transform_points(p.transform_points(pts)), pts, atol=1e-10)


# --------------------------------------------------------------------------- transform_points


def test_transform_points_hand_values():
    p = Pose(rot_z(np.pi / 2), [1.0, 2.0, 3.0])
    out = p.transform_points(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(out, [[1.0, 3.0, 3.0], [0.0, 2.0, 3.0], [1.0, 2.0, 4.0]], atol=1e-12)


@pytest.mark.parametrize("shape", [(3,), (5, 3), (2, 4, 3), (0, 3)])
def test_transform_points_keeps_leading_shape(shape):
    rng = np.random.default_rng(5)
    p = random_pose(rng)
    pts = rng.normal(size=shape)
    out = p.transform_points(pts)
    assert out.shape == shape
    flat = pts.reshape(-1, 3)
    np.testing.assert_allclose(out.reshape(-1, 3), flat @ p.rotation.T + p.translation)


def test_transform_points_planar_input_returns_xy():
    p = Pose.planar(10.0, -5.0, np.pi / 2)
    out = p.transform_points(np.array([[1.0, 0.0], [0.0, 2.0]]))
    assert out.shape == (2, 2)
    np.testing.assert_allclose(out, [[10.0, -4.0], [8.0, -5.0]], atol=1e-12)


def test_transform_points_planar_batched_shape():
    p = Pose.planar(1.0, 2.0, 0.3)
    pts = np.random.default_rng(6).normal(size=(3, 4, 2))
    out = p.transform_points(pts)
    assert out.shape == (3, 4, 2)
    full = p.transform_points(np.concatenate([pts, np.zeros((3, 4, 1))], axis=-1))
    np.testing.assert_allclose(out, full[..., :2])


def test_transform_points_planar_input_lies_on_z0_under_a_tilted_pose():
    # (..., 2) points are on z = 0 of the source frame; a non-planar pose still applies fully
    # and the z of the result (including the z translation) is dropped.
    p = Pose.from_xyz_ypr(0.0, 0.0, 7.0, 0.0, np.pi / 2, 0.0)
    # Pitch 90 deg: source x -> world -z, so (2, 3) -> (0, 3, 7 - 2) -> xy (0, 3).
    np.testing.assert_allclose(p.transform_points([2.0, 3.0]), [0.0, 3.0], atol=1e-12)


def test_transform_points_does_not_mutate_input():
    pts = np.array([[1.0, 2.0, 3.0]])
    before = pts.copy()
    Pose.planar(1.0, 1.0, 1.0).transform_points(pts)
    np.testing.assert_array_equal(pts, before)


# --------------------------------------------------------------------------- validity


def test_is_valid_for_proper_rotations():
    rng = np.random.default_rng(7)
    assert all(random_pose(rng).is_valid() for _ in range(10))


def test_is_valid_rejects_reflection():
    assert not Pose(np.diag([1.0, 1.0, -1.0]), np.zeros(3)).is_valid()


def test_is_valid_rejects_scaled_rotation():
    assert not Pose(2.0 * np.eye(3), np.zeros(3)).is_valid()


def test_is_valid_rejects_shear():
    r = np.eye(3)
    r[0, 1] = 0.1
    assert not Pose(r, np.zeros(3)).is_valid()


def test_is_valid_tolerance():
    r = rot_z(0.5)
    r[0, 0] += 1e-6
    assert Pose(r, np.zeros(3)).is_valid()
    assert not Pose(r, np.zeros(3)).is_valid(tol=1e-9)


def test_is_valid_rejects_non_finite():
    r = np.eye(3)
    r[1, 2] = np.nan
    assert not Pose(r, np.zeros(3)).is_valid()
    assert not Pose(np.eye(3), [0.0, np.inf, 0.0]).is_valid()
    assert not Pose(np.eye(3), [np.nan, 0.0, 0.0]).is_valid()


def test_to_dict_round_trip():
    p = Pose.from_xyz_ypr(1.0, 2.0, 3.0, 0.1, 0.2, 0.3)
    d = p.to_dict()
    q = Pose(d["rotation"], d["translation"])
    np.testing.assert_allclose(q.as_matrix(), p.as_matrix())


# --------------------------------------------------------------------------- camera mount


def test_optical_from_body_is_a_proper_rotation():
    assert Pose(OPTICAL_FROM_BODY, np.zeros(3)).is_valid()


def test_camera_from_body_mount_at_origin_is_optical_axes():
    cam_from_world = camera_from_body_mount(Pose.identity())
    np.testing.assert_allclose(cam_from_world.rotation, OPTICAL_FROM_BODY)
    np.testing.assert_allclose(cam_from_world.translation, 0.0)
    # Forward -> optical +z, left -> optical -x, up -> optical -y.
    np.testing.assert_allclose(cam_from_world.transform_points([1.0, 0.0, 0.0]), [0.0, 0.0, 1.0])
    np.testing.assert_allclose(cam_from_world.transform_points([0.0, 1.0, 0.0]), [-1.0, 0.0, 0.0])
    np.testing.assert_allclose(cam_from_world.transform_points([0.0, 0.0, 1.0]), [0.0, -1.0, 0.0])


def test_camera_from_body_mount_with_position_and_yaw():
    # Camera at (10, 5, 3) looking along world +y (yaw 90 deg): body left is world -x.
    cam_from_world = camera_from_body_mount(Pose.from_xyz_ypr(10.0, 5.0, 3.0, np.pi / 2))
    assert cam_from_world.is_valid()
    np.testing.assert_allclose(cam_from_world.transform_points([10.0, 5.0, 3.0]), [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(cam_from_world.transform_points([10.0, 9.0, 3.0]), [0.0, 0.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(cam_from_world.transform_points([9.0, 5.0, 3.0]), [-1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(cam_from_world.transform_points([11.0, 5.0, 3.0]), [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(cam_from_world.transform_points([10.0, 5.0, 1.0]), [0.0, 2.0, 0.0], atol=1e-12)


def test_camera_from_body_mount_pitched_down_sees_ground_below_centre():
    # Pitched down 45 deg at height 2: the ground point 2 m ahead lies on the optical axis.
    cam_from_world = camera_from_body_mount(Pose.from_xyz_ypr(0.0, 0.0, 2.0, 0.0, np.pi / 4))
    np.testing.assert_allclose(
        cam_from_world.transform_points([2.0, 0.0, 0.0]), [0.0, 0.0, 2.0 * np.sqrt(2.0)], atol=1e-12
    )
