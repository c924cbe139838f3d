"""SE(3) rigid transforms.

Naming convention used across the project: ``a_from_b`` maps points expressed in
frame ``b`` into frame ``a``, so ``a_from_b @ b_from_c`` is ``a_from_c``.

Frames:
- world: intersection map frame, z up, ground at z = 0.
- ego: vehicle frame, x forward, y left, z up, origin on the ground under the rear axle.
- camera: OpenCV optical frame, x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class Pose:
    """A rigid transform ``p_a = R @ p_b + t`` (rotation (3, 3), translation (3,))."""

    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self) -> None:
        rot = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        trans = np.asarray(self.translation, dtype=np.float64).reshape(3)
        object.__setattr__(self, "rotation", rot)
        object.__setattr__(self, "translation", trans)

    @staticmethod
    def identity() -> Pose:
        return Pose(np.eye(3), np.zeros(3))

    @staticmethod
    def from_matrix(matrix: np.ndarray) -> Pose:
        """From a 4x4 homogeneous matrix."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"pose matrix must be 4x4, got {m.shape}")
        return Pose(m[:3, :3], m[:3, 3])

    @staticmethod
    def from_xyz_ypr(x: float, y: float, z: float, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> Pose:
        """Intrinsic z-y'-x'' (yaw, pitch, roll) Euler angles in radians, z up."""
        rot = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
        return Pose(rot, np.array([x, y, z]))

    @staticmethod
    def planar(x: float, y: float, yaw: float) -> Pose:
        """A ground-plane pose (z = 0, rotation about z only)."""
        return Pose.from_xyz_ypr(x, y, 0.0, yaw)

    def as_matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    @property
    def yaw(self) -> float:
        """Heading of the x axis in the parent frame, radians."""
        return float(np.arctan2(self.rotation[1, 0], self.rotation[0, 0]))

    def inverse(self) -> Pose:
        rot_t = self.rotation.T
        return Pose(rot_t, -rot_t @ self.translation)

    def __matmul__(self, other: Pose) -> Pose:
        return Pose(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)

    def transform_points(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) points in the source frame -> (..., 3) in the target frame.

        (..., 2) points are taken to lie on z = 0 and come back as (..., 2) (x, y).
        """
        pts = np.asarray(points, dtype=np.float64)
        planar = pts.shape[-1] == 2
        if planar:
            pts = np.concatenate([pts, np.zeros(pts.shape[:-1] + (1,))], axis=-1)
        out = pts @ self.rotation.T + self.translation
        return out[..., :2] if planar else out

    def is_valid(self, tol: float = 1e-4) -> bool:
        """True if the rotation is orthonormal with determinant +1 and all values are finite."""
        r = self.rotation
        return bool(
            np.all(np.isfinite(r))
            and np.all(np.isfinite(self.translation))
            and np.allclose(r @ r.T, np.eye(3), atol=tol)
            and abs(np.linalg.det(r) - 1.0) < tol
        )

    def to_dict(self) -> dict[str, list]:
        return {"rotation": self.rotation.tolist(), "translation": self.translation.tolist()}


# Rotation taking ego-style axes (x forward, y left, z up) to the OpenCV optical frame
# (x right, y down, z forward): optical x = -ego y, optical y = -ego z, optical z = ego x.
OPTICAL_FROM_BODY = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def camera_from_body_mount(world_from_body: Pose) -> Pose:
    """Extrinsic (camera_from_world) for a camera whose body axes (x forward, y left,
    z up) sit at ``world_from_body``."""
    world_from_camera = world_from_body @ Pose(OPTICAL_FROM_BODY.T, np.zeros(3))
    return world_from_camera.inverse()
