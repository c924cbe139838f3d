"""The synthetic generator: realism bounds, determinism, the geographic split, GT consistency."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from shared.data.format import MapFile, read_model
from shared.data.loader import V2IDataset, validate_dataset
from shared.data.synthetic.config import load_config
from shared.data.synthetic.generate import generate, plan
from shared.data.synthetic.layout import make_intersection
from shared.data.synthetic.rigs import make_rsu
from shared.data.synthetic.traffic import APPROACH_M, make_ego, make_traffic
from shared.map_elements import MapClass, transform_elements
from tests.conftest import small_config


def tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def test_layouts_are_varied_and_realistic() -> None:
    arm_counts, skewed = set(), 0
    for i in range(30):
        inter = make_intersection(f"i{i}", np.random.default_rng(i))
        arm_counts.add(len(inter.arms))
        angles = np.degrees(np.sort([a.angle for a in inter.arms]))
        gaps = np.diff(np.concatenate([angles, angles[:1] + 360]))
        skewed += bool(np.any(np.abs(gaps - 90) > 5) and np.any(np.abs(gaps - 120) > 5))
        for arm in inter.arms:
            assert 3.0 <= arm.lane_width <= 3.75
            assert 1 <= arm.lanes_in <= 3 and 1 <= arm.lanes_out <= 3
            assert arm.crosswalk_width is None or 3.0 <= arm.crosswalk_width <= 5.0
        classes = {e.cls for e in inter.elements}
        assert {MapClass.DIVIDER, MapClass.STOP_LINE} <= classes
    assert arm_counts == {3, 4}
    assert skewed > 10, "approach angles should not all be right angles"


def test_vehicles_drive_at_10hz_within_speed_bounds() -> None:
    rng = np.random.default_rng(3)
    inter = make_intersection("i", rng)
    ego = make_ego(inter, rng)
    others = make_traffic(inter, ego, 8, True, rng)
    assert others[0].kind == "truck" and others[0].route is ego.route and others[0].s0 > ego.s0
    for v in [ego, *others]:
        assert v.speed == 0.0 or 5.0 <= v.speed <= 15.0
    a, b = ego.pose_at(1.0), ego.pose_at(1.1)
    step = np.linalg.norm(b.translation - a.translation)
    assert step == pytest.approx(ego.speed * 0.1, rel=0.05)


def test_ego_drives_start_where_the_config_says() -> None:
    inter = make_intersection("i", np.random.default_rng(3))
    starts = [make_ego(inter, np.random.default_rng(k)).s0 for k in range(50)]
    assert all(APPROACH_M - 45.0 <= s <= APPROACH_M - 10.0 for s in starts)  # the default 10-45 m
    near = [make_ego(inter, np.random.default_rng(k), (0.0, 5.0)).s0 for k in range(50)]
    assert all(APPROACH_M - 5.0 <= s <= APPROACH_M for s in near)
    with pytest.raises(ValueError, match="ego_start_m must be 0 <= min <= max <= 70"):
        load_config("tiny", ego_start_m=(30.0, 10.0))


def test_rsu_cameras_on_poles_look_down_at_the_junction() -> None:
    for seed in range(10):
        rng = np.random.default_rng(seed)
        inter = make_intersection("i", rng)
        rsu = make_rsu(inter, 320, 180, rng)
        assert 1 <= len(rsu.cameras) <= 4
        for rc in rsu.cameras:
            assert 6.0 <= rc.camera.center_world[2] <= 12.0
            optical_axis = rc.camera.world_from_camera.rotation[:, 2]
            assert optical_axis[2] < -np.sin(np.radians(10)), "pitched down at least 10 deg"
            hit, ok = rc.camera.unproject_to_ground(np.array([rc.camera.width / 2, rc.camera.height / 2]))
            to_center = np.linalg.norm(rc.camera.center_world[:2] - inter.center)
            assert ok and np.linalg.norm(hit[:2] - inter.center) < to_center, "looks into the junction"


def test_paper_preset_reproduces_the_benchmark_split() -> None:
    cfg = load_config("paper")
    tasks = plan(cfg)
    counts = {"train": 0, "val": 0}
    inter_split: dict[int, set[str]] = {}
    for t in tasks:
        counts[t.split] += t.frames
        inter_split.setdefault(t.index, set()).add(t.split)
    assert counts == {"train": 10669, "val": 4585}
    assert len(inter_split) == 28 and all(len(s) == 1 for s in inter_split.values())
    assert cfg.front_image.width == 1920 and cfg.front_image.height == 1080


def test_split_is_geographic_and_sized(small_dataset: Path) -> None:
    ds = V2IDataset(small_dataset)
    by_split: dict[str, set[str]] = {"train": set(), "val": set()}
    for s in ds:
        by_split[s.split].add(s.intersection)
    assert not by_split["train"] & by_split["val"]
    assert len(V2IDataset(small_dataset, "train")) == 6 and len(V2IDataset(small_dataset, "val")) == 3
    assert validate_dataset(small_dataset) == []


def test_samples_are_consistent(small_dataset: Path) -> None:
    ds = V2IDataset(small_dataset)
    for sample in ds:
        assert sample.roadside and sample.rsu_grids
        for r in sample.roadside:
            assert abs(r.view.timestamp_us - sample.timestamp_us) < 60_000, "RSU frame within a 10 Hz period"
        mount_height = sample.camera_from_ego.inverse().translation[2]
        assert 1.4 <= mount_height <= 1.6
        for e in sample.gt:
            assert np.all(sample.bev.contains(e.points)), "GT is clipped to the ego range"
        # every GT piece lies on an element of the intersection's world map
        world_map = read_model(small_dataset / f"maps/{sample.intersection}.json", MapFile)
        world_pts = np.concatenate([np.asarray(e.pts) for e in world_map.elements])
        for e in transform_elements(sample.gt, sample.ego_pose):
            if e.cls is not MapClass.PED_CROSSING:  # crossings gain vertices on the clip edge
                d = np.linalg.norm(e.points[[0, -1], None] - world_pts[None], axis=-1).min(axis=1)
                assert np.all(d < 60.0)


def test_generation_is_deterministic_and_worker_independent(tmp_path: Path, small_dataset: Path) -> None:
    generate(small_config(), tmp_path / "b", workers=2, progress=False)
    assert tree_digest(small_dataset) == tree_digest(tmp_path / "b")
    generate(small_config(seed=1), tmp_path / "c", workers=1, progress=False)
    assert tree_digest(small_dataset) != tree_digest(tmp_path / "c")


def test_refuses_to_overwrite_without_being_asked(tmp_path: Path) -> None:
    keep = tmp_path / "notes.txt"
    keep.write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        generate(small_config(), tmp_path, workers=1, progress=False)
    assert keep.read_text() == "mine"
