"""Tests for shared.data.dair_v2x on the hand-made fixture tests/fixtures/dair_v2x.

The fixture (one intersection "yizhuang10", map maps/hdmap10.json, 64x48 images):
- vehicle LiDAR at world (100, 50 + 5 i, 2), heading +90 deg (ego x = world +y, ego y = world -x), built as
  novatel_to_world (identity rotation, t = (100, 51 + 5 i, 1.5)) @ lidar_to_novatel (Rz(+90), t = (0, -1,
  0.5)); the map is 2-D, so the ego frame is the LiDAR frame LIDAR_HEIGHT_M = 2 m lower, on the road
  (world z = 0, which the reader keeps); front camera level, 1 m ahead of the LiDAR and 0.5 m below it
  (1.5 m above the ground), K = [[32, 0, 32], [0, 32, 24], [0, 0, 1]];
- virtual LiDAR at world (110, 70, 6), heading -90 deg; roadside camera on it, pitched 45 deg down,
  K = [[40, 0, 32], [0, 40, 24], [0, 0, 1]]; pair 0 has system_error_offset (0.5, -0.25), pair 1 "";
- lane boundaries x = 98.25 and x = 101.75 for y in [40, 90], stop line y = 70 across the lane,
  crosswalk x in [96, 104], y in [73, 77].
"""

from __future__ import annotations

import argparse
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from shared.data.dair_v2x import RSU_GRID, add_import_parser, convert_dair_v2x, read_dair_v2x
from shared.data.format import DatasetError
from shared.data.loader import V2IDataset, validate_dataset
from shared.data.sample import CameraView, Sample
from shared.geometry import BevGrid
from shared.map_elements import MapClass

FIXTURE = Path(__file__).parent / "fixtures" / "dair_v2x"
# The real DAIR-V2X-I virtuallidar_to_camera "rotation" of frame 000009 (rows are not unit vectors).
DAIR_I_MATRIX = [
    [-0.0638033225610772, -0.9910914864003576, -0.04429948490729328],
    [-0.2102873406178483, 0.043997692433495696, -0.7987692871343754],
    [0.97575114561348, -0.06031492538699515, -0.17158543199893228],
]


@pytest.fixture(scope="module")
def samples() -> list[Sample]:
    return read_dair_v2x(FIXTURE)


@pytest.fixture
def dair(tmp_path: Path) -> Path:
    """A writable copy of the fixture."""
    return Path(shutil.copytree(FIXTURE, tmp_path / "dair"))


def edit(path: Path, change: Callable[[object], object]) -> None:
    """Rewrite a JSON file with ``change`` applied: in place, or its return value if that is a list / dict."""
    data = json.loads(path.read_text())
    new = change(data)
    path.write_text(json.dumps(new if isinstance(new, list | dict) else data))


def by_class(sample: Sample, cls: MapClass) -> list[np.ndarray]:
    return [e.points for e in sample.gt if e.cls is cls]


def ring(points: np.ndarray) -> list[tuple[float, float]]:
    """A polygon's vertex set, independent of start vertex and direction."""
    return sorted((round(float(x), 6), round(float(y), 6)) for x, y in points)


def test_pairs_metadata_and_image_sizes(samples: list[Sample]) -> None:
    assert [s.token for s in samples] == ["000000_000000", "000001_000001"]
    assert [s.frame for s in samples] == [0, 1]
    assert {s.intersection for s in samples} == {"yizhuang10"}
    assert {s.sequence for s in samples} == {"0000"}
    assert {s.split for s in samples} == {"val"}
    assert [s.timestamp_us for s in samples] == [1626155123061000, 1626155123161000]
    assert [s.roadside[0].view.timestamp_us for s in samples] == [1626155123031000, 1626155123131000]
    for s in samples:
        assert s.bev == BevGrid()
        assert s.front.name == "front"
        assert s.front.image_path == FIXTURE / f"vehicle-side/image/{s.token[:6]}.jpg"
        # front size read from the JPEG (no width/height in its intrinsics); roadside size from its calib
        assert (s.front.camera.width, s.front.camera.height) == (64, 48)
        assert (s.roadside[0].view.camera.width, s.roadside[0].view.camera.height) == (64, 48)
        assert s.roadside[0].rsu_id == "yizhuang10"
    assert read_dair_v2x(FIXTURE, split="train")[0].split == "train"


def test_ego_pose_is_world_from_lidar_through_the_novatel(samples: list[Sample]) -> None:
    for i, s in enumerate(samples):
        # the LiDAR at world z = 2, moved down its 2 m to the road
        np.testing.assert_allclose(s.ego_pose.translation, [100.0, 50.0 + 5 * i, 0.0], atol=1e-12)
        np.testing.assert_allclose(s.ego_pose.rotation @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(s.ego_pose.rotation @ [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], atol=1e-12)
        assert s.ego_pose.yaw == pytest.approx(np.pi / 2)
        # camera_from_ego is lidar_to_camera from 2 m lower: the camera centre is 1 m ahead of the LiDAR,
        # 0.5 m below it, 1.5 m above the road
        np.testing.assert_allclose(s.camera_from_ego.inverse().translation, [1.0, 0.0, 1.5], atol=1e-12)


@pytest.mark.parametrize(("i", "x0"), [(0, 0.0), (1, 5.0)])
def test_gt_in_ego_frame_is_hand_computed(samples: list[Sample], i: int, x0: float) -> None:
    """World y maps to ego x = y - (50 + x0); world x to ego y = 100 - x; clipped to x <= 30."""
    s = samples[i]
    dividers = by_class(s, MapClass.DIVIDER)
    assert len(dividers) == 2 and len(s.gt) == 4
    np.testing.assert_allclose(dividers[0], [[-10.0 - x0, 1.75], [30.0, 1.75]], atol=1e-9)
    np.testing.assert_allclose(dividers[1], [[-10.0 - x0, -1.75], [30.0, -1.75]], atol=1e-9)
    (stop,) = by_class(s, MapClass.STOP_LINE)
    np.testing.assert_allclose(stop, [[20.0 - x0, 1.75], [20.0 - x0, -1.75]], atol=1e-9)
    (crossing,) = by_class(s, MapClass.PED_CROSSING)
    expected = np.array([[23.0, 4.0], [23.0, -4.0], [27.0, -4.0], [27.0, 4.0]]) - [x0, 0.0]
    assert ring(crossing) == ring(expected)
    # and back: gt_world is the map, in world coordinates
    world_stop = next(e.points for e in s.gt_world() if e.cls is MapClass.STOP_LINE)
    np.testing.assert_allclose(world_stop, [[98.25, 70.0], [101.75, 70.0]], atol=1e-9)


def test_gt_is_clipped_to_the_bev_range() -> None:
    small = BevGrid(front=10.0, rear=5.0, left=15.0, right=15.0)
    s = read_dair_v2x(FIXTURE, bev=small)[0]
    assert [e.cls for e in s.gt] == [MapClass.DIVIDER, MapClass.DIVIDER]
    np.testing.assert_allclose(s.gt[0].points, [[-5.0, 1.75], [10.0, 1.75]], atol=1e-9)


def test_front_camera_projects_ground_points_where_the_calibration_says(samples: list[Sample]) -> None:
    """Ego (10, 0, 0) is 9 m ahead of and 1.5 m below the camera: u = 32, v = 24 + 32 * 1.5 / 9;
    ego (10, 2, 0) is 2 m left as well: u = 32 - 32 * 2 / 9."""
    for i, s in enumerate(samples):
        ground = np.array([[100.0, 60.0 + 5 * i, 0.0], [98.0, 60.0 + 5 * i, 0.0]])
        uv, visible = s.front.camera.project(ground)
        np.testing.assert_allclose(
            uv, [[32.0, 24.0 + 16.0 / 3.0], [32.0 - 64.0 / 9.0, 24.0 + 16.0 / 3.0]], atol=1e-9
        )
        assert visible.all()
        back, hit = s.front.camera.unproject_to_ground(uv)
        assert hit.all()
        np.testing.assert_allclose(back, ground, atol=1e-9)


def test_system_error_offset_shifts_the_roadside_camera(samples: list[Sample], dair: Path) -> None:
    """The 45-deg-down camera 6 m up sees the ground point 6 m ahead (world -y) at the principal point."""
    cam0, cam1 = (s.roadside[0].view.camera for s in samples)
    np.testing.assert_allclose(cam0.center_world, [110.5, 69.75, 6.0], atol=1e-9)  # offset (0.5, -0.25)
    np.testing.assert_allclose(cam1.center_world, [110.0, 70.0, 6.0], atol=1e-9)  # offset ""
    np.testing.assert_allclose(cam0.project(np.array([[110.5, 63.75, 0.0]]))[0], [[32.0, 24.0]], atol=1e-9)
    np.testing.assert_allclose(cam1.project(np.array([[110.0, 64.0, 0.0]]))[0], [[32.0, 24.0]], atol=1e-9)
    np.testing.assert_allclose(cam0.camera_from_world.rotation, cam1.camera_from_world.rotation, atol=1e-12)

    def offsets(pairs: list) -> None:
        pairs[0]["system_error_offset"] = {"delta_x": 2.0, "delta_y": "3.0"}

    edit(dair / "cooperative/data_info.json", offsets)
    # with no system_error_offset in the pair, the virtuallidar_to_world file's relative_error applies
    edit(
        dair / "infrastructure-side/calib/virtuallidar_to_world/000001.json",
        lambda d: d.update(relative_error={"delta_x": 1.0, "delta_y": -1.0}),
    )
    shifted = read_dair_v2x(dair)
    np.testing.assert_allclose(shifted[0].roadside[0].view.camera.center_world, [112.0, 73.0, 6.0], atol=1e-9)
    np.testing.assert_allclose(shifted[1].roadside[0].view.camera.center_world, [111.0, 69.0, 6.0], atol=1e-9)
    np.testing.assert_allclose(shifted[0].front.camera.center_world, samples[0].front.camera.center_world)


def test_one_rsu_grid_per_infrastructure_side(samples: list[Sample]) -> None:
    for s in samples:
        (grid,) = s.rsu_grids
        assert grid.rsu_id == "yizhuang10" and grid.grid == RSU_GRID
        assert (RSU_GRID.front, RSU_GRID.rear, RSU_GRID.left, RSU_GRID.right, RSU_GRID.resolution) == (
            50.0,
            50.0,
            50.0,
            50.0,
            0.5,
        )
        np.testing.assert_allclose(grid.world_from_grid.translation, [110.5, 69.75, 0.0], atol=1e-9)
        assert grid.world_from_grid.yaw == pytest.approx(-np.pi / 2)


def assert_views_equal(a: CameraView, b: CameraView) -> None:
    assert (a.name, a.timestamp_us, a.camera.width, a.camera.height) == (
        b.name,
        b.timestamp_us,
        b.camera.width,
        b.camera.height,
    )
    np.testing.assert_array_equal(a.camera.intrinsics, b.camera.intrinsics)
    pose_a, pose_b = a.camera.camera_from_world, b.camera.camera_from_world
    np.testing.assert_array_equal(pose_a.as_matrix(), pose_b.as_matrix())
    assert a.image_path.read_bytes() == b.image_path.read_bytes()


def test_convert_then_load_gives_the_same_samples(samples: list[Sample], tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert convert_dair_v2x(FIXTURE, out) == 2
    ds = V2IDataset(out)
    assert ds.index.source == "dair-v2x" and ds.bev == BevGrid() and len(ds) == 2
    assert validate_dataset(out) == []
    assert json.loads((out / "maps/yizhuang10.json").read_text())["intersection"] == "yizhuang10"
    for a, b in zip(samples, ds, strict=True):
        assert (a.token, a.intersection, a.sequence, a.frame, a.split, a.bev) == (
            b.token,
            b.intersection,
            b.sequence,
            b.frame,
            b.split,
            b.bev,
        )
        for pa, pb in [(a.ego_pose, b.ego_pose), (a.camera_from_ego, b.camera_from_ego)]:
            np.testing.assert_array_equal(pa.as_matrix(), pb.as_matrix())
        assert b.front.image_path.parent == out / "images"
        assert_views_equal(a.front, b.front)
        assert [r.rsu_id for r in a.roadside] == [r.rsu_id for r in b.roadside]
        for ra, rb in zip(a.roadside, b.roadside, strict=True):
            assert_views_equal(ra.view, rb.view)
        for ga, gb in zip(a.rsu_grids, b.rsu_grids, strict=True):
            assert (ga.rsu_id, ga.grid) == (gb.rsu_id, gb.grid)
            np.testing.assert_array_equal(ga.world_from_grid.as_matrix(), gb.world_from_grid.as_matrix())
        assert [e.cls for e in a.gt] == [e.cls for e in b.gt]
        for ea, eb in zip(a.gt, b.gt, strict=True):
            np.testing.assert_array_equal(ea.points, eb.points)
    with pytest.raises(DatasetError, match="not empty"):
        convert_dair_v2x(FIXTURE, out)


def test_dair_v2x_c_pairs_by_image_path(dair: Path, samples: list[Sample]) -> None:
    def drop_frames(pairs: list) -> None:
        for p in pairs:
            del p["vehicle_frame"], p["infrastructure_frame"], p["vehicle_sequence"]

    edit(dair / "cooperative/data_info.json", drop_frames)
    for side in ("vehicle-side", "infrastructure-side"):
        edit(dair / side / "data_info.json", lambda frames: [{**f, "frame_id": None} for f in frames])
    again = read_dair_v2x(dair)
    assert [s.token for s in again] == [s.token for s in samples]
    np.testing.assert_array_equal(again[1].ego_pose.as_matrix(), samples[1].ego_pose.as_matrix())


def test_lane_without_boundaries_uses_its_centerline_and_junction_lanes_are_skipped(dair: Path) -> None:
    def centerline_only(m: dict) -> None:
        lane = m["LANE"]["1001"]
        del lane["left_boundary"], lane["right_boundary"]
        m["LANE"]["1002"] = {**lane, "is_intersection": True, "centerline": [[90, 60], [110.0, 60.0, 0.5]]}

    edit(dair / "maps/hdmap10.json", centerline_only)
    (divider,) = by_class(read_dair_v2x(dair)[0], MapClass.DIVIDER)
    np.testing.assert_allclose(divider, [[-10.0, 0.0], [15.0, 0.0], [30.0, 0.0]], atol=1e-9)


def test_non_orthonormal_camera_extrinsic_keeps_the_dair_projection(dair: Path) -> None:
    """DAIR-V2X-I ships *_to_camera matrices that are not rotations; the pixels of K [M | t] must stay."""
    t = [-5.779144404715124, 6.037615758600886, 1.0636424034755758]
    edit(
        dair / "infrastructure-side/calib/virtuallidar_to_camera/000001.json",
        lambda d: {"rotation": DAIR_I_MATRIX, "translation": [[v] for v in t]},
    )
    cam = read_dair_v2x(dair)[1].roadside[0].view.camera
    assert cam.problems() == []
    vl = np.array([[10.0, 1.0, -6.0], [20.0, -3.0, -6.0], [15.0, 4.0, -2.0]])  # virtual LiDAR frame
    world = vl @ np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).T + [110.0, 70.0, 6.0]
    k = np.array([[40.0, 0.0, 32.0], [0.0, 40.0, 24.0], [0.0, 0.0, 1.0]])
    uvw = (vl @ np.array(DAIR_I_MATRIX).T + t) @ k.T
    uv, _ = cam.project_camera_points(cam.to_camera(world))
    np.testing.assert_allclose(uv, uvw[:, :2] / uvw[:, 2:], atol=1e-6)


def _del(path: str) -> Callable[[Path], None]:
    return lambda root: (root / path).unlink()


def _json(path: str, change: Callable) -> Callable[[Path], None]:
    return lambda root: edit(root / path, change)


ERRORS = {
    "missing calib file": (
        _del("vehicle-side/calib/lidar_to_novatel/000001.json"),
        ["vehicle-side/calib/lidar_to_novatel/000001.json", "calib_lidar_to_novatel"],
    ),
    "cam_K wrong length": (
        _json("vehicle-side/calib/camera_intrinsic/000000.json", lambda d: d.update(cam_K=d["cam_K"][:8])),
        ["vehicle-side/calib/camera_intrinsic/000000.json", "cam_K"],
    ),
    "non-orthonormal rotation": (
        _json(
            "vehicle-side/calib/novatel_to_world/000000.json",
            lambda d: d.update(rotation=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]),
        ),
        ["calib/novatel_to_world/000000.json", "'rotation'", "orthonormal"],
    ),
    "nested rotation": (
        _json(
            "vehicle-side/calib/lidar_to_novatel/000000.json",
            lambda d: d["transform"].update(rotation=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]),
        ),
        ["lidar_to_novatel/000000.json", "transform.rotation"],
    ),
    "singular camera extrinsic": (
        _json(
            "infrastructure-side/calib/virtuallidar_to_camera/000000.json",
            lambda d: d.update(rotation=[[1, 0, 0], [1, 0, 0], [0, 0, 1]]),
        ),
        ["virtuallidar_to_camera/000000.json", "rotation"],
    ),
    "unknown vehicle frame": (
        _json("cooperative/data_info.json", lambda d: d[1].update(vehicle_frame="000042")),
        ["cooperative/data_info.json", "pair 1", "vehicle_frame", "000042"],
    ),
    "unknown infrastructure image": (
        _json(
            "cooperative/data_info.json",
            lambda d: [
                {k: v for k, v in p.items() if k != "infrastructure_frame"}
                | {"infrastructure_image_path": "infrastructure-side/image/000099.jpg"}
                for p in d
            ],
        ),
        ["cooperative/data_info.json", "infrastructure_image_path", "000099"],
    ),
    "timestamp not in microseconds": (
        _json("vehicle-side/data_info.json", lambda d: d[0].update(image_timestamp="1626155123061")),
        ["vehicle-side/data_info.json", "0.image_timestamp", "16-digit"],
    ),
    "data_info field missing": (
        _json("infrastructure-side/data_info.json", lambda d: d[0].pop("calib_virtuallidar_to_world_path")),
        ["infrastructure-side/data_info.json", "calib_virtuallidar_to_world_path"],
    ),
    "missing image": (_del("vehicle-side/image/000000.jpg"), ["vehicle-side/image/000000.jpg", "image_path"]),
    "missing map": (_del("maps/hdmap10.json"), ["maps", "yizhuang10", "hdmap10"]),
    "bad map point": (
        _json("maps/hdmap10.json", lambda d: d["CROSSWALK"]["3001"].update(polygon=["(abc)"])),
        ["maps/hdmap10.json", "CROSSWALK.3001.polygon"],
    ),
    "no intersection": (
        _json(
            "infrastructure-side/data_info.json",
            lambda d: [f.update(intersection_loc="") for f in d] and None,
        ),
        ["infrastructure-side/data_info.json", "intersection_loc"],
    ),
    "corrupt JSON": (
        lambda root: (root / "cooperative/data_info.json").write_text("[{"),
        ["cooperative/data_info.json", "corrupt JSON"],
    ),
}


@pytest.mark.parametrize("case", sorted(ERRORS))
def test_bad_input_gives_a_one_line_error_naming_file_and_field(dair: Path, case: str) -> None:
    breaks, expected = ERRORS[case]
    breaks(dair)
    with pytest.raises(DatasetError) as info:
        read_dair_v2x(dair)
    message = str(info.value)
    assert "\n" not in message
    for part in expected:
        assert part in message, f"{part!r} not in {message!r}"


def test_import_dair_subcommand(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="v2i dataset")
    add_import_parser(parser.add_subparsers(dest="command", required=True))
    maps = Path(shutil.copytree(FIXTURE / "maps", tmp_path / "elsewhere"))
    src = Path(shutil.copytree(FIXTURE, tmp_path / "src"))
    shutil.rmtree(src / "maps")
    args = parser.parse_args(["import-dair", str(src), str(tmp_path / "out"), "--maps", str(maps)])
    assert args.func(args) == 0
    assert "converted 2 samples" in capsys.readouterr().out
    assert len(V2IDataset(tmp_path / "out")) == 2
    args = parser.parse_args(["import-dair", str(src), str(tmp_path / "out2")])  # no maps in SRC/maps
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "yizhuang10" in err and err.count("\n") == 1
    (tmp_path / "file").write_text("")
    args = parser.parse_args(["import-dair", str(src), str(tmp_path / "file" / "out"), "--maps", str(maps)])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert (
        err.startswith(f"error: {tmp_path / 'file' / 'out'}: cannot write the dataset there")
        and err.count("\n") == 1
    )
