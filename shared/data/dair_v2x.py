"""Reader for the DAIR-V2X cooperative / V2X-Seq-SPD folder format, and its converter to our format.

Layout: cooperative/data_info.json (pairs: vehicle_frame / infrastructure_frame, else the root-relative
vehicle_image_path / infrastructure_image_path; system_error_offset); vehicle-side/, infrastructure-side/
data_info.json (frames: image_path, image_timestamp, calib_*_path, relative to the side's folder); maps/
hdmap{N}.json (LANE / STOPLINE / CROSSWALK in world coordinates, points as "(x, y)" strings).
A DAIR ``x_to_y`` file holds p_y = R p_x + t, i.e. the pose y_from_x. The ego frame is the vehicle LiDAR:
ego_pose = world_from_lidar = world_from_novatel (novatel_to_world) @ novatel_from_lidar (lidar_to_novatel,
under "transform"); camera_from_ego = camera_from_lidar (lidar_to_camera); roadside camera_from_world =
camera_from_virtuallidar @ inverse(world_from_virtuallidar), whose translation gets (delta_x, delta_y, 0)
added: the pair's system_error_offset, else the virtuallidar_to_world file's relative_error. A *_to_camera
"rotation" need not be orthonormal (DAIR-V2X-I's are not): K [M | t] is RQ-decomposed into K' [R | t'].
GT: lane left/right_boundary (else its centerline; is_intersection lanes skipped) -> divider, STOPLINE
centerline -> stop_line, CROSSWALK polygon -> ped_crossing; projected vertically onto the ego plane, clipped
to the BEV. RSU grid: one per infrastructure side (rsu_id = intersection_loc), RSU_GRID (50 m each way, 0.5 m
cells) on the ground under the corrected virtual LiDAR of the first pair using it, x along its heading.
cam_D is ignored (pinhole); the image size comes from the intrinsics, else from the image.
"""

from __future__ import annotations

import argparse
import posixpath
import re
import shutil
import sys
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import cv2
import numpy as np
import scipy.linalg
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, RootModel, field_validator

from shared.data import format as fmt
from shared.data.format import DatasetError, read_model
from shared.data.sample import CameraView, RoadsideView, RsuGrid, Sample
from shared.geometry import BevGrid, PinholeCamera, Pose
from shared.io import write_json_atomic
from shared.map_elements import MapClass, MapElement, clip_elements, drop_closing_vertex

RSU_GRID = BevGrid(front=50.0, rear=50.0, left=50.0, right=50.0, resolution=0.5)
ROTATION_TOL = 1e-2  # max |R R^T - I| accepted; accepted rotations are snapped to the nearest rotation
FRONT_CAMERA, ROADSIDE_CAMERA = "front", "roadside"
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


def _to_xy(points: Any) -> Any:
    """HD map points: "(x, y)" strings as published; [x, y(, z)] lists are accepted too."""
    if not isinstance(points, list):
        return points
    out = []
    for p in points:
        nums = _NUMBER.findall(p) if isinstance(p, str) else None
        if nums is not None and len(nums) < 2:
            raise ValueError(f"point {p!r} is not '(x, y)'")
        out.append([float(n) for n in nums[:2]] if nums is not None else p[:2] if isinstance(p, list) else p)
    return out


Polyline = Annotated[list[Annotated[list[Num], Field(min_length=2, max_length=2)]], BeforeValidator(_to_xy)]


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
    """World-frame map elements (x, y), in file order: dividers, stop lines, crossings."""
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


def world_to_ego_plane(points_xy: np.ndarray, world_from_ego: Pose) -> np.ndarray:
    """(N, 2) world (x, y) -> ego (x, y) of the ego-plane point straight above/below (gt_world's inverse)."""
    r, t = world_from_ego.rotation, world_from_ego.translation
    return np.linalg.solve(r[:2, :2], (np.asarray(points_xy)[:, :2] - t[:2]).T).T


class _Side:
    """One side's data_info.json, its frames indexed by key and by root-relative image path."""

    def __init__(self, root: Path, name: str, schema: type[SideFrame]) -> None:
        self.dir, self.info = root / name, root / name / "data_info.json"
        frames = read_model(self.info, RootModel[list[schema]]).root
        self.by_key = {f.key: f for f in frames}
        self.by_path = {posixpath.normpath(f"{name}/{f.image_path}"): f for f in frames}

    def lookup(self, pair: CooperativePair, side: str, i: int, coop: Path) -> Any:
        fields = [f for f in (f"{side}_frame", f"{side}_image_path") if getattr(pair, f)]
        if not fields:
            raise DatasetError(f"{coop}: pair {i}: neither '{side}_frame' nor '{side}_image_path' is given")
        value = getattr(pair, fields[0])
        by_path = fields[0].endswith("_path")
        hit = self.by_path.get(posixpath.normpath(value)) if by_path else self.by_key.get(value)
        if hit is None:
            raise DatasetError(
                f"{coop}: pair {i} field '{fields[0]}': no {side} frame {value!r} in {self.info}"
            )
        return hit

    def calib(self, frame: SideFrame, field: str, schema: type[Any]) -> Any:
        path = self.dir / getattr(frame, field)
        if not path.is_file():
            raise DatasetError(
                f"{path}: calibration file is missing (field '{field}' of frame '{frame.key}' in {self.info})"
            )
        return read_model(path, schema)

    def view(self, frame: SideFrame, name: str, extrinsic: str, world_from: Pose) -> tuple[CameraView, Pose]:
        """The view of ``frame`` and camera_from_src; ``extrinsic`` names its src -> camera calibration."""
        intr: IntrinsicCalib = self.calib(frame, "calib_camera_intrinsic_path", IntrinsicCalib)
        image = self.dir / frame.image_path
        if not image.is_file():
            raise DatasetError(
                f"{image}: image file is missing (field 'image_path' of frame '{frame.key}' in {self.info})"
            )
        width, height = intr.width, intr.height
        if not (width and height):
            pixels = cv2.imread(str(image), cv2.IMREAD_UNCHANGED)
            if pixels is None:
                raise DatasetError(f"{image}: image cannot be decoded (expected a JPEG or PNG)")
            height, width = pixels.shape[:2]
        k, intr_path = np.reshape(intr.cam_K, (3, 3)), self.dir / frame.calib_camera_intrinsic_path
        problems = PinholeCamera(k, Pose.identity(), width, height).problems()
        if problems:
            raise DatasetError(f"{intr_path}: field 'cam_K': {problems[0]}")
        k, camera_from_src = self.calib(frame, extrinsic, CameraExtrinsicCalib).pinhole(k)
        camera = PinholeCamera(k, camera_from_src @ world_from.inverse(), width, height)
        return CameraView(name, image, camera, frame.image_timestamp), camera_from_src


def _read(root: Path, bev: BevGrid, map_dir: Path | None, split: str) -> tuple[list[Sample], dict[str, list]]:
    """The samples and each intersection's world-frame map elements."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: DAIR-V2X folder does not exist")
    map_dir = Path(map_dir) if map_dir is not None else root / "maps"
    coop = root / "cooperative" / "data_info.json"
    pairs = read_model(coop, RootModel[list[CooperativePair]]).root
    vehicles = _Side(root, "vehicle-side", VehicleFrame)
    infras = _Side(root, "infrastructure-side", InfraFrame)
    world_maps: dict[str, list[MapElement]] = {}
    grids: dict[str, RsuGrid] = {}
    samples: list[Sample] = []
    for i, pair in enumerate(pairs):
        veh: VehicleFrame = vehicles.lookup(pair, "vehicle", i, coop)
        inf: InfraFrame = infras.lookup(pair, "infrastructure", i, coop)
        novatel_from_lidar = vehicles.calib(veh, "calib_lidar_to_novatel_path", LidarToNovatelCalib).transform
        world_from_novatel = vehicles.calib(veh, "calib_novatel_to_world_path", RigidCalib).pose()
        ego_pose = world_from_novatel @ novatel_from_lidar.pose()
        front, camera_from_ego = vehicles.view(veh, FRONT_CAMERA, "calib_lidar_to_camera_path", ego_pose)
        to_world = infras.calib(inf, "calib_virtuallidar_to_world_path", VirtualLidarToWorldCalib)
        offset = pair.system_error_offset or to_world.relative_error or Offset()
        world_from_vl = Pose(to_world.pose().rotation, to_world.pose().translation + offset.xyz())
        roadside, _ = infras.view(inf, ROADSIDE_CAMERA, "calib_virtuallidar_to_camera_path", world_from_vl)
        loc = inf.intersection_loc or veh.intersection_loc
        if not loc:
            raise DatasetError(f"{infras.info}: frame '{inf.key}' field 'intersection_loc' is empty")
        if loc not in world_maps:
            world_maps[loc] = hdmap_elements(read_model(find_hdmap(map_dir, loc), HdMapFile))
        t = world_from_vl.translation
        grid = grids.setdefault(loc, RsuGrid(loc, RSU_GRID, Pose.planar(t[0], t[1], world_from_vl.yaw)))
        ego_elements = [MapElement(e.cls, world_to_ego_plane(e.points, ego_pose)) for e in world_maps[loc]]
        samples.append(
            Sample(
                token=re.sub(r"[^A-Za-z0-9_.-]", "_", f"{veh.key}_{inf.key}"),
                intersection=loc,
                sequence=pair.vehicle_sequence or veh.sequence_id or veh.batch_id or "",
                frame=int(veh.key) if veh.key.isdigit() else i,
                split=split,
                ego_pose=ego_pose,
                camera_from_ego=camera_from_ego,
                front=front,
                roadside=[RoadsideView(loc, roadside)],
                rsu_grids=[grid],
                bev=bev,
                gt=clip_elements(ego_elements, bev.x_range, bev.y_range),
            )
        )
    tokens = [s.token for s in samples]
    if len(set(tokens)) != len(tokens):
        raise DatasetError(f"{coop}: frame pair '{max(tokens, key=tokens.count)}' is listed more than once")
    return samples, world_maps


def read_dair_v2x(
    root: Path, bev: BevGrid | None = None, map_dir: Path | None = None, split: str = "val"
) -> list[Sample]:
    """Each cooperative pair as a Sample in ``split``; map_dir defaults to root/maps, bev to BevGrid()."""
    return _read(root, bev or BevGrid(), map_dir, split)[0]


def _elements(elements: list[MapElement]) -> list[fmt.ElementModel]:
    return [fmt.ElementModel(cls=e.cls, pts=e.points[:, :2].tolist()) for e in elements]


def _camera_fields(view: CameraView, out_dir: Path, token: str) -> dict:
    """Copy the view's image to images/<token>_<name>.<ext>; the CameraModel fields of the view."""
    image = f"images/{token}_{view.name}{view.image_path.suffix.lower() or '.jpg'}"
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(view.image_path, out_dir / image)
    cam = view.camera
    return dict(
        name=view.name,
        image=image,
        timestamp_us=view.timestamp_us,
        width=cam.width,
        height=cam.height,
        intrinsics=cam.intrinsics.tolist(),
    )


def convert_dair_v2x(
    root: Path, out_dir: Path, bev: BevGrid | None = None, map_dir: Path | None = None, split: str = "val"
) -> int:
    """Write a DAIR-V2X folder in our on-disk format (index.json last); returns the number of samples."""
    bev = bev or BevGrid()
    samples, world_maps = _read(root, bev, map_dir, split)
    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise DatasetError(f"{out_dir}: output folder is not empty")
    for s in samples:
        front = fmt.FrontCameraModel(
            **_camera_fields(s.front, out_dir, s.token), camera_from_ego=fmt.PoseModel.of(s.camera_from_ego)
        )
        roadside = [
            fmt.RoadsideCameraModel(
                **_camera_fields(r.view, out_dir, s.token),
                rsu_id=r.rsu_id,
                camera_from_world=fmt.PoseModel.of(r.view.camera.camera_from_world),
            )
            for r in s.roadside
        ]
        write_json_atomic(
            out_dir / "samples" / f"{s.token}.json",
            fmt.SampleFile(
                token=s.token,
                intersection=s.intersection,
                sequence=s.sequence,
                frame=s.frame,
                split=s.split,
                ego_pose=fmt.PoseModel.of(s.ego_pose),
                front=front,
                roadside=roadside,
                gt=_elements(s.gt),
            ),
        )
    for loc, elements in world_maps.items():
        write_json_atomic(
            out_dir / "maps" / f"{loc}.json", fmt.MapFile(intersection=loc, elements=_elements(elements))
        )
    rsus = {s.intersection: s.rsu_grids for s in samples}  # the same grid list for all its samples
    intersections = [
        fmt.IntersectionModel(
            id=loc,
            split=split,
            map=f"maps/{loc}.json",
            rsus=[
                fmt.RsuModel(
                    rsu_id=g.rsu_id,
                    grid=fmt.GridModel.of(g.grid),
                    world_from_grid=fmt.PoseModel.of(g.world_from_grid),
                )
                for g in rsus.get(loc, [])
            ],
        )
        for loc in world_maps
    ]
    write_json_atomic(
        out_dir / "index.json",
        fmt.IndexFile(
            source="dair-v2x",
            generator={"reader": __name__, "root": str(root), "map_dir": str(map_dir or Path(root) / "maps")},
            bev=fmt.GridModel.of(bev),
            intersections=intersections,
            samples=[
                fmt.SampleRef(token=s.token, split=s.split, path=f"samples/{s.token}.json") for s in samples
            ],
        ),
    )
    return len(samples)


def run_import(args: argparse.Namespace) -> int:
    """``import-dair SRC DST [--maps DIR]``: convert, print the count; bad input: print it, return 2."""
    try:
        n = convert_dair_v2x(args.src, args.dst, map_dir=args.maps, split=args.split)
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"converted {n} samples from {args.src} into {args.dst}")
    return 0


def add_import_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``import-dair`` subcommand (its handler in ``func``) to an argparse subparsers object."""
    p = subparsers.add_parser("import-dair", help="convert a DAIR-V2X / V2X-Seq-SPD cooperative folder")
    p.add_argument("src", metavar="SRC", type=Path, help="folder holding cooperative/, vehicle-side/, ...")
    p.add_argument("dst", metavar="DST", type=Path, help="output dataset folder (absent or empty)")
    p.add_argument("--maps", metavar="DIR", type=Path, default=None, help="HD map folder (default SRC/maps)")
    p.add_argument("--split", default="val", help="split given to every sample (default val)")
    p.set_defaults(func=run_import)
    return p
