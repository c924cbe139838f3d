"""Reader turning DAIR-V2X cooperative / V2X-Seq-SPD pairs into Samples, its converter, and ``import-dair``.

The file schemas live in shared.data.dair_v2x_files. world_from_lidar = world_from_novatel (novatel_to_world)
@ novatel_from_lidar (lidar_to_novatel, under "transform"); camera_from_lidar is lidar_to_camera; roadside
camera_from_world = camera_from_virtuallidar @ inverse(world_from_virtuallidar), whose translation gets
(delta_x, delta_y, 0) added: the pair's system_error_offset, else the virtuallidar_to_world file's
relative_error.

Ground: the network lifts BEV cells from z = 0 of the ego frame and of the RSU grid, where the dataset format
puts the road (docs/DATASET.md). A DAIR LiDAR is about 2 m above the road and the DAIR world z is an altitude
(about 18 m on the published intersections), so the reader moves both frames onto the road:
- ego frame: the vehicle LiDAR frame moved down its own z axis (the vehicle stands on the road) to the road:
  to the map's elevation under the LiDAR where the HD map gives z (exact, slopes included), else by
  LIDAR_HEIGHT_M = 2.0 m. The calibration cannot say: lidar_to_novatel only ties the LiDAR to the GNSS unit,
  whose height above the road no file gives; 2.0 m is where DAIR-V2X-V's own 3-D labels put the bottom of
  nearby cars (z = -1.9 to -2.0 in the LiDAR frame). The published V2X-Seq maps are 2-D: the 2.0 m applies.
- world frame: moved down by each intersection's road elevation (the median of its frames' ego origins), so
  its road is at z = 0 and its RSU grid lies on it. x and y are DAIR's.
GT: the intersection's HD map elements projected vertically onto the ego plane, clipped to the BEV.
RSU grid: one per infrastructure side (rsu_id = intersection_loc), RSU_GRID (50 m each way, 0.5 m cells)
on the ground under the corrected virtual LiDAR of the first pair using it, x along its heading.
The image size comes from the intrinsics, else from the image.
"""

from __future__ import annotations

import argparse
import posixpath
import re
import shutil
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import RootModel

from shared.data import format as fmt
from shared.data.dair_v2x_files import (
    CameraExtrinsicCalib,
    CooperativePair,
    HdMapFile,
    InfraFrame,
    IntrinsicCalib,
    LidarToNovatelCalib,
    Offset,
    RigidCalib,
    SideFrame,
    VehicleFrame,
    VirtualLidarToWorldCalib,
    find_hdmap,
    hdmap_elements,
)
from shared.data.format import DatasetError, read_model
from shared.data.sample import CameraView, RoadsideView, RsuGrid, Sample
from shared.geometry import BevGrid, PinholeCamera, Pose
from shared.io import write_json_atomic
from shared.map_elements import MapElement, clip_elements

RSU_GRID = BevGrid(front=50.0, rear=50.0, left=50.0, right=50.0, resolution=0.5)
FRONT_CAMERA, ROADSIDE_CAMERA = "front", "roadside"
LIDAR_HEIGHT_M = 2.0  # the vehicle LiDAR above the road where the map gives no z (see the module docstring)
MAP_GROUND_RADIUS_M = 20.0  # a 3-D map line farther than this from the vehicle says nothing of its road
LIDAR_HEIGHTS_M = (0.3, 5.0)  # a map road outside this below the LiDAR: map and poses disagree in z


def map_ground_z(
    elements: list[MapElement], xy: np.ndarray, radius: float = MAP_GROUND_RADIUS_M
) -> float | None:
    """The elevation of the map's 3-D lines at their point nearest (horizontally) to world ``xy``,
    interpolated along the segment; None if no 3-D line passes within ``radius``."""
    lines = [np.vstack([e.points, e.points[:1]]) if e.closed else e.points for e in elements]
    segments = [np.stack([p[:-1], p[1:]], axis=1) for p in lines if p.shape[1] == 3 and len(p) > 1]
    if not segments:
        return None
    a, b = np.moveaxis(np.concatenate(segments), 1, 0)  # (S, 3) each
    ab = b[:, :2] - a[:, :2]
    s = np.clip(((xy[:2] - a[:, :2]) * ab).sum(1) / np.maximum((ab * ab).sum(1), 1e-12), 0.0, 1.0)
    nearest = a + s[:, None] * (b - a)
    dist = np.linalg.norm(nearest[:, :2] - xy[:2], axis=1)
    i = int(np.argmin(dist))
    return float(nearest[i, 2]) if dist[i] <= radius else None


def lidar_height(world_from_lidar: Pose, world_map: list[MapElement], where: str) -> float:
    """How far the ego origin lies below the LiDAR along its z axis: down to the map's road (world z)
    right under it where the map gives z, else LIDAR_HEIGHT_M. ``where`` names the map and frame."""
    t = world_from_lidar.translation
    road_z = map_ground_z(world_map, t)
    if road_z is None:
        return LIDAR_HEIGHT_M
    height = float((t[2] - road_z) / world_from_lidar.rotation[2, 2])
    low, high = LIDAR_HEIGHTS_M
    if not low <= height <= high:
        raise DatasetError(
            f"{where}: the map's road (z = {road_z:.2f}) is {height:.2f} m below the LiDAR, not {low} to "
            f"{high} m: the map and the poses disagree in z"
        )
    return height


def lowered(sample: Sample, z: float) -> Sample:
    """``sample`` in its world frame moved up by ``z`` (the intersection's road at world z = 0)."""
    up = Pose(np.eye(3), [0.0, 0.0, z])
    ego_pose = up.inverse() @ sample.ego_pose
    # the front camera as the loader rebuilds it, so that a converted dataset reads back the same
    front = replace(sample.front.camera, camera_from_world=sample.camera_from_ego @ ego_pose.inverse())
    roadside = [
        replace(r, view=replace(r.view, camera=replace(c, camera_from_world=c.camera_from_world @ up)))
        for r in sample.roadside
        for c in [r.view.camera]
    ]
    return replace(sample, ego_pose=ego_pose, front=replace(sample.front, camera=front), roadside=roadside)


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
    map_paths: dict[str, Path] = {}
    grids: dict[str, RsuGrid] = {}
    samples: list[Sample] = []
    for i, pair in enumerate(pairs):
        veh: VehicleFrame = vehicles.lookup(pair, "vehicle", i, coop)
        inf: InfraFrame = infras.lookup(pair, "infrastructure", i, coop)
        loc = inf.intersection_loc or veh.intersection_loc
        if not loc:
            raise DatasetError(f"{infras.info}: frame '{inf.key}' field 'intersection_loc' is empty")
        if loc not in world_maps:
            map_paths[loc] = find_hdmap(map_dir, loc)
            world_maps[loc] = hdmap_elements(read_model(map_paths[loc], HdMapFile))
        novatel_from_lidar = vehicles.calib(veh, "calib_lidar_to_novatel_path", LidarToNovatelCalib).transform
        world_from_novatel = vehicles.calib(veh, "calib_novatel_to_world_path", RigidCalib).pose()
        world_from_lidar = world_from_novatel @ novatel_from_lidar.pose()
        front, camera_from_lidar = vehicles.view(
            veh, FRONT_CAMERA, "calib_lidar_to_camera_path", world_from_lidar
        )
        where = f"{map_paths[loc]}: vehicle frame '{veh.key}'"
        lidar_from_ego = Pose(np.eye(3), [0.0, 0.0, -lidar_height(world_from_lidar, world_maps[loc], where)])
        ego_pose, camera_from_ego = world_from_lidar @ lidar_from_ego, camera_from_lidar @ lidar_from_ego
        to_world = infras.calib(inf, "calib_virtuallidar_to_world_path", VirtualLidarToWorldCalib)
        offset = pair.system_error_offset or to_world.relative_error or Offset()
        world_from_vl = Pose(to_world.pose().rotation, to_world.pose().translation + offset.xyz())
        roadside, _ = infras.view(inf, ROADSIDE_CAMERA, "calib_virtuallidar_to_camera_path", world_from_vl)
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
    road = {
        loc: float(np.median([s.ego_pose.translation[2] for s in samples if s.intersection == loc]))
        for loc in world_maps
    }
    return [lowered(s, road[s.intersection]) for s in samples], world_maps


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
    except OSError as exc:
        print(f"error: {args.dst}: cannot write the dataset there ({exc.strerror or exc})", file=sys.stderr)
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
