"""The typed sample every data source produces and every consumer reads."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from shared.geometry import BevGrid, PinholeCamera, Pose
from shared.map_elements import MapElement, transform_elements


@dataclass(frozen=True)
class CameraView:
    """One captured image and the camera that took it.

    camera.camera_from_world places the camera in the world frame at capture time;
    timestamp_us is the capture time on that camera's own clock (microseconds).
    """

    name: str
    image_path: Path
    camera: PinholeCamera
    timestamp_us: int


@dataclass(frozen=True)
class RoadsideView:
    rsu_id: str
    view: CameraView


@dataclass(frozen=True)
class RsuGrid:
    """The RSU's BEV grid, fixed in the intersection's world frame."""

    rsu_id: str
    grid: BevGrid
    world_from_grid: Pose


@dataclass(frozen=True)
class Sample:
    """A cooperative frame: the ego front camera, the roadside cameras, and the ego-frame GT.

    ego_pose: world_from_ego at the front camera's capture time.
    camera_from_ego: the front camera's mounting calibration.
    gt: map elements in the ego frame, clipped to ``bev`` (x forward, y left, metres).
    """

    token: str
    intersection: str
    sequence: str
    frame: int
    split: str
    ego_pose: Pose
    camera_from_ego: Pose
    front: CameraView
    roadside: list[RoadsideView]
    rsu_grids: list[RsuGrid]
    bev: BevGrid
    gt: list[MapElement] = field(default_factory=list)

    @property
    def timestamp_us(self) -> int:
        return self.front.timestamp_us

    def gt_world(self) -> list[MapElement]:
        """The GT elements in world coordinates (z = 0)."""
        return transform_elements(self.gt, self.ego_pose)
