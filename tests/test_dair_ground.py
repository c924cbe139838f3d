"""The DAIR-V2X reader puts the road at z = 0 of the ego frame and of the world (so of the RSU grid).

Fixture tests/fixtures/dair_v2x/elevated (made by its make_fixture.py): road at DAIR world z = 20, vehicle
LiDAR 1.8 m above it, map points "(x, y, z)"; its images are the map painted at the true road height with
the raw calibration. The view transforms lift BEV cells from z = 0 of the ego frame (front camera, through
camera_from_ego) and of the RSU grid (roadside cameras, through camera_from_world @ world_from_grid): the
sample's GT, lifted so, must land on the painted lines, and must not with the ego frame left at the LiDAR
or the grid left at DAIR's z = 0.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.data.dair_v2x import LIDAR_HEIGHT_M, convert_dair_v2x, map_ground_z, read_dair_v2x
from shared.data.dair_v2x_files import HdMapFile, hdmap_elements
from shared.data.format import DatasetError
from shared.data.loader import V2IDataset, validate_dataset
from shared.data.sample import Sample
from shared.geometry import PinholeCamera
from shared.map_elements import MapClass, MapElement
from shared.model.inputs import rsu_map

ELEVATED = Path(__file__).parent / "fixtures" / "dair_v2x" / "elevated"
ROAD_Z, LIDAR_ABOVE_ROAD = 20.0, 1.8
BACKGROUND = 60  # the painted images' grey road


@pytest.fixture(scope="module")
def sample() -> Sample:
    (s,) = read_dair_v2x(ELEVATED)
    return s


@pytest.fixture
def elevated(tmp_path: Path) -> Path:
    return Path(shutil.copytree(ELEVATED, tmp_path / "elevated"))


def set_map_z(root: Path, z: float | None) -> None:
    """Rewrite the map's points at elevation ``z`` ("(x, y)" strings, as published, for None)."""
    path = root / "maps/hdmap11.json"

    def point(p: str) -> str:
        x, y = (float(v) for v in p.strip("()").split(",")[:2])
        return f"({x}, {y})" if z is None else f"({x}, {y}, {z})"

    data = json.loads(path.read_text())
    for group in data.values():
        for item in group.values():
            for key in ("centerline", "left_boundary", "right_boundary", "polygon"):
                if key in item:
                    item[key] = [point(p) for p in item[key]]
    path.write_text(json.dumps(data))


def paint_distances(image: Path, camera: PinholeCamera, points_cam: np.ndarray) -> np.ndarray:
    """Pixels from each point (camera frame) that projects into the image to the nearest painted pixel."""
    painted = (cv2.imread(str(image)) != BACKGROUND).any(axis=-1)
    to_paint = cv2.distanceTransform((~painted).astype(np.uint8), cv2.DIST_L2, 5)
    uv, in_front = camera.project_camera_points(points_cam)
    px = np.round(uv[in_front]).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < camera.width) & (px[:, 1] >= 0) & (px[:, 1] < camera.height)
    return to_paint[px[inside, 1], px[inside, 0]]


def assert_lands(distances: np.ndarray) -> None:
    assert len(distances) > 100 and np.mean(distances <= 1.0) >= 0.97 and np.mean(distances) < 0.1


def assert_misses(distances: np.ndarray) -> None:
    # lines seen along their length still cross the paint here and there: judged on the mean
    assert np.mean(distances) > 2.0 and np.mean(distances <= 1.0) < 0.2


def lifted(elements: list[MapElement], z: float) -> np.ndarray:
    """(N, 3): every element resampled to 100 points, at height z of its frame."""
    xy = np.concatenate([e.resampled(100) for e in elements])
    return np.column_stack([xy, np.full(len(xy), z)])


def test_the_road_is_at_z_0_of_the_ego_frame_and_of_the_world(sample: Sample) -> None:
    # the LiDAR (world z = 21.8) moved down to the map's road, and the world moved down 20 m with it
    np.testing.assert_allclose(sample.ego_pose.translation, [100.0, 55.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(sample.camera_from_ego.inverse().translation, [1.0, 0.0, 1.3], atol=1e-9)
    np.testing.assert_allclose(sample.front.camera.center_world, [100.0, 56.0, 1.3], atol=1e-9)
    np.testing.assert_allclose(sample.roadside[0].view.camera.center_world, [100.0, 80.0, 6.0], atol=1e-9)
    (grid,) = sample.rsu_grids
    np.testing.assert_allclose(grid.world_from_grid.translation, [100.0, 80.0, 0.0], atol=1e-9)
    assert [e.cls for e in sample.gt].count(MapClass.DIVIDER) == 2 and len(sample.gt) == 4


def test_front_gt_on_the_ego_ground_lands_on_the_painted_lines(sample: Sample) -> None:
    image, camera = sample.front.image_path, sample.front.camera
    cam_from_ego = sample.camera_from_ego  # what the network's view transforms get
    assert_lands(paint_distances(image, camera, cam_from_ego.transform_points(lifted(sample.gt, 0.0))))
    # control: the ego frame left at the LiDAR, 1.8 m above the road
    above = cam_from_ego.transform_points(lifted(sample.gt, LIDAR_ABOVE_ROAD))
    assert_misses(paint_distances(image, camera, above))


def test_rsu_grid_gt_on_the_grid_ground_lands_on_the_painted_lines(sample: Sample) -> None:
    camera, (grid,) = sample.roadside[0].view.camera, sample.rsu_grids
    image = sample.roadside[0].view.image_path
    in_grid = rsu_map(sample.gt_world(), grid.grid, grid.world_from_grid)
    cam_from_grid = camera.camera_from_world @ grid.world_from_grid  # as shared.model.inputs builds it
    assert_lands(paint_distances(image, camera, cam_from_grid.transform_points(lifted(in_grid, 0.0))))
    # control: the grid left at DAIR's world z = 0, 20 m below the road
    below = cam_from_grid.transform_points(lifted(in_grid, -ROAD_Z))
    assert_misses(paint_distances(image, camera, below))


def test_without_map_z_the_ego_frame_is_the_lidar_height_lower(elevated: Path) -> None:
    set_map_z(elevated, None)  # the published maps are 2-D
    (s,) = read_dair_v2x(elevated)
    assert LIDAR_HEIGHT_M == 2.0
    # the ego origin 2 m below the LiDAR, so the camera 0.5 m below the LiDAR is 1.5 m above it
    np.testing.assert_allclose(s.camera_from_ego.inverse().translation, [1.0, 0.0, 1.5], atol=1e-9)
    # the world's road is that ground (21.8 - 2 = 19.8): the ego origin at 0, the RSU camera 6.2 m up
    np.testing.assert_allclose(s.ego_pose.translation, [100.0, 55.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(s.roadside[0].view.camera.center_world, [100.0, 80.0, 6.2], atol=1e-9)


def test_map_road_far_from_the_lidar_is_a_one_line_error(elevated: Path) -> None:
    set_map_z(elevated, 0.0)  # e.g. a map in another height datum: 21.8 m below the LiDAR
    with pytest.raises(DatasetError) as info:
        read_dair_v2x(elevated)
    message = str(info.value)
    assert "\n" not in message
    for part in ("maps/hdmap11.json", "vehicle frame '000010'", "21.80 m below the LiDAR"):
        assert part in message, f"{part!r} not in {message!r}"


def test_map_ground_z_interpolates_the_nearest_3d_line() -> None:
    slope = MapElement(MapClass.DIVIDER, [[0.0, 0.0, 10.0], [100.0, 0.0, 20.0]])
    flat = MapElement(MapClass.DIVIDER, [[0.0, 0.0], [100.0, 0.0]])  # 2-D: no elevation
    assert map_ground_z([slope], np.array([30.0, 5.0, 99.0])) == pytest.approx(13.0)
    assert map_ground_z([slope], np.array([30.0, 25.0])) is None  # farther than MAP_GROUND_RADIUS_M
    assert map_ground_z([flat], np.array([30.0, 0.0])) is None
    crossing = MapElement(MapClass.PED_CROSSING, [[0, 0, 1], [4, 0, 1], [4, 4, 3], [0, 4, 3]])
    assert map_ground_z([crossing], np.array([-1.0, 2.0])) == pytest.approx(2.0)  # its closing edge


def test_hdmap_points_keep_z_only_where_a_line_has_it_throughout() -> None:
    hdmap = HdMapFile.model_validate(
        {
            "LANE": {
                "1": {"centerline": ["(1, 2, 3)", "(4, 5, 6)"]},
                "2": {"centerline": [[1, 2], [4, 5, 6]]},
            }
        }
    )
    a, b = hdmap_elements(hdmap)
    np.testing.assert_array_equal(a.points, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(b.points, [[1, 2], [4, 5]])


def test_convert_keeps_the_ground(sample: Sample, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert convert_dair_v2x(ELEVATED, out) == 1
    assert validate_dataset(out) == []
    (loaded,) = V2IDataset(out)
    for a, b in [(sample.ego_pose, loaded.ego_pose), (sample.camera_from_ego, loaded.camera_from_ego)]:
        np.testing.assert_array_equal(a.as_matrix(), b.as_matrix())
    for a, b in [(sample.front, loaded.front), (sample.roadside[0].view, loaded.roadside[0].view)]:
        np.testing.assert_array_equal(
            a.camera.camera_from_world.as_matrix(), b.camera.camera_from_world.as_matrix()
        )
    grid = loaded.rsu_grids[0].world_from_grid
    np.testing.assert_array_equal(grid.as_matrix(), sample.rsu_grids[0].world_from_grid.as_matrix())
