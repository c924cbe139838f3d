"""Pinhole cameras: projection with near-plane clipping, unprojection to the ground."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry.pose import Pose

NEAR_PLANE_M = 0.1


@dataclass(frozen=True)
class PinholeCamera:
    """An undistorted pinhole camera.

    intrinsics: K (3, 3); camera_from_world: extrinsic pose (OpenCV optical frame);
    width, height: image size in pixels.
    """

    intrinsics: np.ndarray
    camera_from_world: Pose
    width: int
    height: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "intrinsics", np.asarray(self.intrinsics, dtype=np.float64).reshape(3, 3))

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float, camera_from_world: Pose) -> PinholeCamera:
        """Square pixels, principal point at the image centre, horizontal field of view."""
        f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2.0)
        k = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
        return PinholeCamera(k, camera_from_world, width, height)

    @property
    def world_from_camera(self) -> Pose:
        return self.camera_from_world.inverse()

    @property
    def center_world(self) -> np.ndarray:
        """(3,) optical centre in world coordinates."""
        return self.world_from_camera.translation

    def problems(self) -> list[str]:
        """Why this calibration is physically impossible (empty if it is fine)."""
        k = self.intrinsics
        found = []
        if self.width <= 0 or self.height <= 0:
            found.append(f"image size must be positive, got {self.width}x{self.height}")
        if not np.all(np.isfinite(k)):
            found.append("intrinsics contain non-finite values")
        elif k[0, 0] <= 0 or k[1, 1] <= 0:
            found.append(f"focal lengths must be positive, got fx={k[0, 0]}, fy={k[1, 1]}")
        elif not np.allclose(k[2], [0.0, 0.0, 1.0]) or abs(k[1, 0]) > 1e-9:
            found.append("intrinsics must be upper triangular with last row [0, 0, 1]")
        if not self.camera_from_world.is_valid():
            found.append("extrinsic rotation is not a proper orthonormal rotation")
        return found

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """(..., 3) world -> (..., 3) camera frame."""
        return self.camera_from_world.transform_points(points_world)

    def project_camera_points(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 3) camera-frame points -> (uv (..., 2), in_front (...,) bool).

        Points at or behind the near plane get NaN pixels and in_front False.
        """
        pts = np.asarray(points_cam, dtype=np.float64)
        in_front = pts[..., 2] > NEAR_PLANE_M
        z = np.where(in_front, pts[..., 2], np.nan)
        uvw = pts @ self.intrinsics.T
        uv = uvw[..., :2] / z[..., None]
        return uv, in_front

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(..., 3) world points -> (uv (..., 2), visible (...,) bool: in front and inside the image)."""
        uv, in_front = self.project_camera_points(self.to_camera(points_world))
        with np.errstate(invalid="ignore"):
            inside = (
                (uv[..., 0] >= 0) & (uv[..., 0] < self.width) & (uv[..., 1] >= 0) & (uv[..., 1] < self.height)
            )
        return uv, in_front & inside

    def project_polyline(self, points_world: np.ndarray, closed: bool = False) -> list[np.ndarray]:
        """Project a 3D polyline, clipping it at the near plane.

        Returns the visible pieces as (M, 2) pixel arrays: a line that passes behind the
        camera is cut where it crosses the near plane instead of wrapping around.
        """
        pts = self.to_camera(np.asarray(points_world, dtype=np.float64))
        if closed and len(pts) > 2:
            pts = np.concatenate([pts, pts[:1]])
        pieces: list[np.ndarray] = []
        current: list[np.ndarray] = []
        for a, b in zip(pts[:-1], pts[1:], strict=True):
            seg = clip_segment_near(a, b)
            if seg is None:
                if len(current) > 1:
                    pieces.append(np.array(current))
                current = []
                continue
            a_c, b_c = seg
            if not current or not np.allclose(current[-1], a_c):
                if len(current) > 1:
                    pieces.append(np.array(current))
                current = [a_c]
            current.append(b_c)
        if len(current) > 1:
            pieces.append(np.array(current))
        return [self._project_clipped(p) for p in pieces]

    def project_polygon(self, points_world: np.ndarray) -> np.ndarray | None:
        """Project a planar 3D polygon clipped to the near plane; (M, 2) pixels or None if hidden."""
        clipped = clip_polygon_near(self.to_camera(np.asarray(points_world, dtype=np.float64)))
        if clipped is None:
            return None
        return self._project_clipped(clipped)

    def _project_clipped(self, points_cam: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points already clipped to z >= near -> (..., 2) pixels.

        Cut points lie on the near plane up to rounding (z may come out a hair below
        NEAR_PLANE_M), so they are divided through directly instead of going through
        project_camera_points' strict in-front test, which would turn them into NaN.
        """
        pts = np.asarray(points_cam, dtype=np.float64)
        uvw = pts @ self.intrinsics.T
        return uvw[..., :2] / pts[..., 2:3]

    def pixel_rays_world(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) pixels -> (..., 3) unit ray directions in the world frame."""
        uv = np.asarray(uv, dtype=np.float64)
        homog = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
        rays_cam = homog @ np.linalg.inv(self.intrinsics).T
        rays = rays_cam @ self.world_from_camera.rotation.T
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True)

    def unproject_to_ground(self, uv: np.ndarray, ground_z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(..., 2) pixels -> (points (..., 3) on z = ground_z, hit (...,) bool).

        Pixels whose ray never meets the ground in front of the camera (above the
        horizon) get NaN points and hit False.
        """
        rays = self.pixel_rays_world(uv)
        origin = self.center_world
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = (ground_z - origin[2]) / rays[..., 2]
        hit = np.isfinite(depth) & (depth > 0)
        depth = np.where(hit, depth, np.nan)
        return origin + rays * depth[..., None], hit

    def ground_homography(self) -> np.ndarray:
        """(3, 3) H mapping world ground points [x, y, 1] (z = 0) to homogeneous pixels."""
        r, t = self.camera_from_world.rotation, self.camera_from_world.translation
        return self.intrinsics @ np.column_stack([r[:, 0], r[:, 1], t])

    def to_dict(self) -> dict:
        return {
            "intrinsics": self.intrinsics.tolist(),
            "camera_from_world": self.camera_from_world.to_dict(),
            "width": self.width,
            "height": self.height,
        }


def clip_segment_near(a: np.ndarray, b: np.ndarray, near: float = NEAR_PLANE_M):
    """Clip the camera-frame segment a-b to z >= near; None if fully behind."""
    za, zb = a[2] - near, b[2] - near
    if za < 0 and zb < 0:
        return None
    if za >= 0 and zb >= 0:
        return a, b
    s = za / (za - zb)
    cut = a + s * (b - a)
    return (cut, b) if za < 0 else (a, cut)


def clip_polygon_near(poly_cam: np.ndarray, near: float = NEAR_PLANE_M) -> np.ndarray | None:
    """Sutherland-Hodgman clip of a camera-frame polygon (M, 3) against z >= near."""
    out = []
    n = len(poly_cam)
    for i in range(n):
        cur, nxt = poly_cam[i], poly_cam[(i + 1) % n]
        cur_in, nxt_in = cur[2] >= near, nxt[2] >= near
        if cur_in:
            out.append(cur)
        if cur_in != nxt_in:
            s = (near - cur[2]) / (nxt[2] - cur[2])
            out.append(cur + s * (nxt - cur))
    return np.array(out) if len(out) >= 3 else None
