"""Schemas and parsing helpers for the DAIR-V2X cooperative / V2X-Seq-SPD JSON files, and readers of one file.

Files: cooperative/data_info.json (pairs: vehicle_frame / infrastructure_frame, else the root-relative
vehicle_image_path / infrastructure_image_path; system_error_offset); vehicle-side/, infrastructure-side/
data_info.json (frames: image_path, image_timestamp, calib_*_path, relative to the side's folder); the calib
files; maps/hdmap{N}.json (LANE / STOPLINE / CROSSWALK in world coordinates, points as "(x, y)" strings;
"(x, y, z)" keeps the elevation, which the reader then takes as the road's).
A DAIR ``x_to_y`` file holds p_y = R p_x + t, i.e. the pose y_from_x. A *_to_camera "rotation" need not be
orthonormal (DAIR-V2X-I's are not): K [M | t] is RQ-decomposed into K' [R | t']. cam_D is ignored (pinhole).
HD map -> world-frame elements: lane left/right_boundary (else its centerline; is_intersection lanes skipped)
-> divider, STOPLINE centerline -> stop_line, CROSSWALK polygon -> ped_crossing.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import scipy.linalg
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator

from shared.data.format import DatasetError
from shared.geometry import Pose
from shared.map_elements import MapClass, MapElement, drop_closing_vertex

ROTATION_TOL = 1e-2  # max |R R^T - I| accepted; accepted rotations are snapped to the nearest rotation
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")

Num = Annotated[float, Field(allow_inf_nan=False)]
Ident = Annotated[str, BeforeValidator(lambda v: str(v) if isinstance(v, int) else v)]
Vec3 = Annotated[list[Num], Field(min_length=3, max_length=3)]


class Loose(BaseModel):
    """DAIR files carry many keys we do not use: extra keys are allowed and ignored."""

    model_config = ConfigDict(extra="ignore")


def _flatten_column(v: Any) -> Any:
    """DAIR writes translations 3x1 ([[x], [y], [z]]); a flat [x, y, z] is accepted too."""
    column = isinstance(v, list) and all(isinstance(e, list) and len(e) == 1 for e in v)
    return [e[0] for e in v] if column else v


class RigidCalib(Loose):
    """An ``x_to_y`` extrinsic file: p_y = rotation @ p_x + translation (the pose y_from_x)."""

    rigid: ClassVar[bool] = True
    rotation: Annotated[list[Vec3], Field(min_length=3, max_length=3)]
    translation: Annotated[Vec3, BeforeValidator(_flatten_column)]

    @field_validator("rotation")
    @classmethod
    def _check_rotation(cls, v: list[list[float]]) -> list[list[float]]:
        r = np.asarray(v)
        if cls.rigid and (np.abs(r @ r.T - np.eye(3)).max() > ROTATION_TOL or np.linalg.det(r) <= 0):
            raise ValueError("not an orthonormal right-handed rotation")
        if np.linalg.det(r) <= 1e-6 * max(np.abs(r).max(), 1e-12) ** 3:
            raise ValueError("not an invertible right-handed 3x3 matrix")
        return v

    def pose(self) -> Pose:
        """The pose, its rotation snapped to the nearest proper rotation (SVD) so small noise stays valid."""
        u, _, vt = np.linalg.svd(np.asarray(self.rotation, dtype=np.float64))
        return Pose(u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt, self.translation)


class CameraExtrinsicCalib(RigidCalib):
    """A ``*_to_camera`` file: its 3x3 need only be invertible, right-handed (DAIR-V2X-I's are not rigid)."""

    rigid: ClassVar[bool] = False

    def pinhole(self, k: np.ndarray) -> tuple[np.ndarray, Pose]:
        """The projection K [M | t] as K' [R | t'], K' upper triangular (K'[2, 2] = 1), R a rotation."""
        upper, q = scipy.linalg.rq(k @ np.asarray(self.rotation))
        d = np.diag(np.sign(np.diag(upper)))
        k2 = upper @ d
        return k2 / k2[2, 2], Pose(d @ q, np.linalg.solve(k2, k @ np.asarray(self.translation)))


class Offset(Loose):
    """A world-frame (delta_x, delta_y) correction in metres; DAIR writes "" for none."""

    delta_x: Num | Literal[""] = 0.0
    delta_y: Num | Literal[""] = 0.0

    def xyz(self) -> np.ndarray:
        return np.array([float(self.delta_x or 0.0), float(self.delta_y or 0.0), 0.0])


class LidarToNovatelCalib(Loose):
    transform: RigidCalib


class VirtualLidarToWorldCalib(RigidCalib):
    relative_error: Offset | Literal[""] | None = None


class IntrinsicCalib(Loose):
    cam_K: Annotated[list[Num], Field(min_length=9, max_length=9, description="3x3 K, row-major")]
    cam_D: list[Num] | None = None
    width: int | None = Field(default=None, gt=0)
    height: int | None = Field(default=None, gt=0)


def _timestamp_us(v: Any) -> Any:
    if not re.fullmatch(r"\d{16}", str(v).strip()):
        raise ValueError(f"expected a 16-digit microsecond timestamp, got {v!r}")
    return int(str(v).strip())


class SideFrame(Loose):
    image_path: str
    image_timestamp: Annotated[int, BeforeValidator(_timestamp_us)]
    calib_camera_intrinsic_path: str
    intersection_loc: str = ""
    frame_id: Ident | None = None
    batch_id: Ident | None = None
    sequence_id: Ident | None = None

    @property
    def key(self) -> str:
        """frame_id (V2X-Seq) or the image file stem (DAIR-V2X-C)."""
        return self.frame_id or Path(self.image_path).stem


class VehicleFrame(SideFrame):
    calib_lidar_to_camera_path: str
    calib_lidar_to_novatel_path: str
    calib_novatel_to_world_path: str


class InfraFrame(SideFrame):
    calib_virtuallidar_to_camera_path: str
    calib_virtuallidar_to_world_path: str


class CooperativePair(Loose):
    vehicle_image_path: str | None = None
    infrastructure_image_path: str | None = None
    vehicle_frame: Ident | None = None
    infrastructure_frame: Ident | None = None
    vehicle_sequence: Ident | None = None
    system_error_offset: Offset | Literal[""] | None = None


def _to_points(points: Any) -> Any:
    """HD map points: "(x, y)" strings as published, "(x, y, z)" or [x, y(, z)] lists; a line keeps z
    only where all its points have it (a z on some points alone says nothing about the others)."""
    if not isinstance(points, list):
        return points
    out = []
    for p in points:
        nums = _NUMBER.findall(p) if isinstance(p, str) else None
        if nums is not None and len(nums) < 2:
            raise ValueError(f"point {p!r} is not '(x, y)' or '(x, y, z)'")
        out.append([float(n) for n in nums[:3]] if nums is not None else p[:3] if isinstance(p, list) else p)
    sizes = {len(p) for p in out if isinstance(p, list)}
    return [p[:2] if isinstance(p, list) else p for p in out] if len(sizes) > 1 else out


Polyline = Annotated[
    list[Annotated[list[Num], Field(min_length=2, max_length=3)]], BeforeValidator(_to_points)
]


class HdLane(Loose):
    centerline: Polyline = Field(default_factory=list)
    left_boundary: Polyline | None = None
    right_boundary: Polyline | None = None
    is_intersection: bool | str | None = None


class HdShape(Loose):
    centerline: Polyline = Field(default_factory=list)  # STOPLINE
    polygon: Polyline = Field(default_factory=list)  # CROSSWALK


class HdMapFile(Loose):
    LANE: dict[str, HdLane] = Field(default_factory=dict)
    STOPLINE: dict[str, HdShape] = Field(default_factory=dict)
    CROSSWALK: dict[str, HdShape] = Field(default_factory=dict)


def hdmap_elements(hdmap: HdMapFile) -> list[MapElement]:
    """World-frame map elements (x, y), or (x, y, z) where the map gives z, in file order: dividers,
    stop lines, crossings."""
    out: list[MapElement] = []
    for lane in hdmap.LANE.values():
        if str(lane.is_intersection).lower() not in ("true", "1"):
            bounds = [b for b in (lane.left_boundary, lane.right_boundary) if b] or [lane.centerline]
            out += [MapElement(MapClass.DIVIDER, line) for line in bounds if len(line) >= 2]
    out += [MapElement(MapClass.STOP_LINE, s.centerline) for s in hdmap.STOPLINE.values() if s.centerline[1:]]
    for cw in hdmap.CROSSWALK.values():
        ring = drop_closing_vertex(np.asarray(cw.polygon, dtype=np.float64))
        if len(ring) >= 3:
            out.append(MapElement(MapClass.PED_CROSSING, ring))
    return out


def find_hdmap(map_dir: Path, intersection: str) -> Path:
    """<loc>.json, else the one *hdmap<N>.json with N the last number in <loc> ("yizhuang10" -> hdmap10)."""
    if (map_dir / f"{intersection}.json").is_file():
        return map_dir / f"{intersection}.json"
    n = int((re.findall(r"\d+", intersection) or ["-1"])[-1])
    hits = sorted(p for p in map_dir.glob("*hdmap*.json") if re.fullmatch(rf".*hdmap0*{n}\.json", p.name))
    if len(hits) != 1:
        raise DatasetError(
            f"{map_dir}: no single HD map for intersection '{intersection}' (looked for "
            f"{intersection}.json, *hdmap{n}.json; found {[p.name for p in hits]})"
        )
    return hits[0]
