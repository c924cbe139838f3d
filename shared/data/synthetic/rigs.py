"""Camera rigs: the ego front camera and the roadside overhead cameras on poles."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.data.synthetic.layout import SIDEWALK_M, Intersection
from shared.geometry import BevGrid, PinholeCamera, Pose
from shared.geometry.pose import camera_from_body_mount

FRONT_MOUNT_X_M = 1.6  # camera ahead of the rear-axle origin, behind the windscreen


@dataclass(frozen=True)
class RoadsideCamera:
    name: str
    camera: PinholeCamera


@dataclass(frozen=True)
class Rsu:
    """One roadside unit: its cameras, its world-fixed BEV grid, and its clock.

    phase_ms: when its 10 Hz camera fires relative to the ego camera;
    clock_offset_ms: what its clock reads minus the ego clock.
    """

    rsu_id: str
    cameras: list[RoadsideCamera]
    grid: BevGrid
    world_from_grid: Pose
    phase_ms: float
    clock_offset_ms: float


def front_camera_mount(rng: np.random.Generator) -> Pose:
    """camera_from_ego for a forward camera ~1.5 m high, pitched slightly down."""
    body = Pose.from_xyz_ypr(
        FRONT_MOUNT_X_M,
        float(rng.normal(0.0, 0.05)),
        float(rng.uniform(1.4, 1.6)),
        yaw=float(rng.normal(0.0, np.radians(0.5))),
        pitch=float(rng.uniform(np.radians(1), np.radians(4))),
    )
    return camera_from_body_mount(body)


def front_camera(
    mount: Pose, world_from_ego: Pose, width: int, height: int, hfov_deg: float
) -> PinholeCamera:
    return PinholeCamera.from_fov(width, height, hfov_deg, mount @ world_from_ego.inverse())


def make_rsu(inter: Intersection, width: int, height: int, rng: np.random.Generator) -> Rsu:
    """1-4 cameras on poles at the junction's corners, 6-12 m high, looking at the junction."""
    n_arms = len(inter.arms)
    corners = rng.permutation(n_arms)[: int(rng.integers(1, min(4, n_arms) + 1))]
    cameras = []
    for k, corner in enumerate(sorted(corners)):
        a, b = inter.arms[corner], inter.arms[(corner + 1) % n_arms]
        bisector = np.angle(np.exp(1j * a.angle) + np.exp(1j * b.angle))
        radius = max(a.box_s, b.box_s) + SIDEWALK_M + float(rng.uniform(2.0, 8.0))
        pos = inter.center + radius * np.array([np.cos(bisector), np.sin(bisector)])
        height_m = float(rng.uniform(6.0, 12.0))
        look_yaw = bisector + np.pi + float(rng.uniform(-np.radians(25), np.radians(25)))
        look_dist = float(rng.uniform(0.4, 1.2)) * radius
        pitch = max(float(np.arctan2(height_m, look_dist)), np.radians(12.0))
        body = Pose.from_xyz_ypr(pos[0], pos[1], height_m, yaw=look_yaw, pitch=pitch)
        hfov = float(rng.uniform(60.0, 90.0))
        cameras.append(
            RoadsideCamera(
                f"rsu_cam{k}", PinholeCamera.from_fov(width, height, hfov, camera_from_body_mount(body))
            )
        )
    return Rsu(
        rsu_id=f"rsu-{inter.id}",
        cameras=cameras,
        grid=BevGrid(front=50.0, rear=50.0, left=50.0, right=50.0, resolution=0.5),
        world_from_grid=Pose.planar(float(inter.center[0]), float(inter.center[1]), 0.0),
        phase_ms=float(rng.uniform(-45.0, 45.0)),
        clock_offset_ms=float(rng.normal(0.0, 4.0)),
    )
