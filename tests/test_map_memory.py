"""Map memory: earlier predictions carried into later frames with the ego motion."""

from __future__ import annotations

import numpy as np
import pytest

from shared.geometry.bev import BevGrid
from shared.geometry.pose import Pose
from shared.map_elements import MapElement
from shared.metrics.chamfer_ap import FrameVectors
from shared.pipeline.map_memory import MapMemory, MapMemoryConfig, aligned

BEV = BevGrid(front=30, rear=30, left=15, right=15, resolution=0.5)
STOP_LINE_X = 25.0  # world x of a stop line across the road, 2 m wide


def ego_at(x: float) -> Pose:
    return Pose.from_xyz_ypr(x, 0.0, 0.0, 0.0)


def stop_line_seen_from(x: float) -> MapElement:
    return MapElement("stop_line", np.array([[STOP_LINE_X - x, -1.0], [STOP_LINE_X - x, 1.0]]))


def test_a_frame_that_misses_an_element_inherits_it_moved_and_decayed() -> None:
    memory = MapMemory(MapMemoryConfig(decay=0.5, merge_m=1.0), BEV)
    first = memory.step(ego_at(0.0), FrameVectors("f0", [stop_line_seen_from(0.0)], np.array([0.8])), 0)
    assert len(first.elements) == 1  # nothing remembered yet
    second = memory.step(ego_at(10.0), FrameVectors("f1", [], np.zeros(0)), 1)
    (carried,) = second.elements
    np.testing.assert_allclose(carried.points, stop_line_seen_from(10.0).points, atol=1e-9)
    assert carried.cls.value == "stop_line" and second.scores[0] == pytest.approx(0.4)
    # two frames on it is 0.8 * 0.5**2, and once it lies behind the BEV's rear edge it is gone
    third = memory.step(ego_at(20.0), FrameVectors("f2", [], np.zeros(0)), 2)
    assert third.scores.tolist() == pytest.approx([0.2])
    memory.step(ego_at(60.0), FrameVectors("f3", [], np.zeros(0)), 3)
    assert memory.step(ego_at(60.0), FrameVectors("f4", [], np.zeros(0)), 4).elements == []


def test_ages_count_frames_not_steps_and_a_pitched_pose_keeps_the_ground() -> None:
    memory = MapMemory(MapMemoryConfig(decay=0.5, merge_m=1.0), BEV)
    memory.step(ego_at(0.0), FrameVectors("f0", [stop_line_seen_from(0.0)], np.array([0.8])), 0)
    (score,) = memory.step(ego_at(10.0), FrameVectors("f3", [], np.zeros(0)), 3).scores  # f1, f2 dropped
    assert score == pytest.approx(0.8 * 0.5**3)
    pitched = Pose.from_xyz_ypr(3.0, 1.0, 5.0, 0.3, pitch=0.05, roll=0.02)
    memory = MapMemory(MapMemoryConfig(decay=0.5, merge_m=1.0), BEV)
    memory.step(pitched, FrameVectors("f0", [stop_line_seen_from(10.0)], np.array([0.8])), 0)
    (carried,) = memory.step(pitched, FrameVectors("f1", [], np.zeros(0)), 1).elements
    np.testing.assert_allclose(carried.points, stop_line_seen_from(10.0).points, atol=1e-9)


def test_what_the_frame_already_predicts_is_not_added_twice() -> None:
    memory = MapMemory(MapMemoryConfig(decay=0.5, merge_m=1.0, confirm=0, fuse=0), BEV)
    memory.step(ego_at(0.0), FrameVectors("f0", [stop_line_seen_from(0.0)], np.array([0.8])), 0)
    near = MapElement("stop_line", stop_line_seen_from(10.0).points + [0.3, 0.0])  # 0.3 m off
    divider = MapElement("divider", stop_line_seen_from(10.0).points)  # same place, other class
    merged = memory.step(ego_at(10.0), FrameVectors("f1", [near, divider], np.array([0.6, 0.5])), 1)
    assert [e.cls.value for e in merged.elements] == ["stop_line", "divider"]
    assert merged.scores.tolist() == pytest.approx([0.6, 0.5])
    # merge_m 0 keeps every remembered element
    memory = MapMemory(MapMemoryConfig(decay=0.5, merge_m=0.0), BEV)
    memory.step(ego_at(0.0), FrameVectors("f0", [stop_line_seen_from(0.0)], np.array([0.8])), 0)
    assert len(memory.step(ego_at(10.0), FrameVectors("f1", [near], np.array([0.6])), 1).elements) == 2


def test_a_remembered_element_confirms_and_places_the_one_that_matches_it() -> None:
    memory = MapMemory(MapMemoryConfig(decay=0.5, merge_m=1.0, confirm=0.5, fuse=1.0), BEV)
    memory.step(ego_at(0.0), FrameVectors("f0", [stop_line_seen_from(0.0)], np.array([0.8])), 0)
    # drawn the other way round and 0.3 m off: the same line, remembered at 0.8 * 0.5 = 0.4
    near = MapElement("stop_line", stop_line_seen_from(10.0).points[::-1] + [0.3, 0.0])
    far = MapElement("stop_line", stop_line_seen_from(10.0).points + [1.5, 0.0])  # past merge_m
    divider = MapElement("divider", stop_line_seen_from(10.0).points)  # other class: untouched
    frame = FrameVectors("f1", [near, far, divider], np.array([0.6, 0.6, 0.5]))
    merged = memory.step(ego_at(10.0), frame, 1)
    assert len(merged.elements) == 3  # covered by the near one, so nothing is added
    assert merged.scores.tolist() == pytest.approx([1 - (1 - 0.6) * (1 - 0.5 * 0.4), 0.6, 0.5])
    # the point mean with weights 0.6 (its own score) and 1.0 * 0.4, point for point: x 0.3 * 0.6
    fused = merged.elements[0].points
    np.testing.assert_allclose(fused[:, 0], STOP_LINE_X - 10.0 + 0.3 * 0.6, atol=1e-9)
    assert fused[0, 1] > fused[-1, 1]  # kept its own direction: aligned, not averaged across
    np.testing.assert_allclose(fused[[0, -1], 1], [1.0, -1.0], atol=1e-9)
    np.testing.assert_array_equal(merged.elements[1].points, far.points)
    np.testing.assert_array_equal(merged.elements[2].points, divider.points)
    # the defaults: the two scores as independent evidence, 1 - (1 - 0.6)(1 - 0.4)
    memory = MapMemory(MapMemoryConfig(decay=0.5, merge_m=1.0), BEV)
    memory.step(ego_at(0.0), FrameVectors("f0", [stop_line_seen_from(0.0)], np.array([0.8])), 0)
    assert memory.step(ego_at(10.0), frame, 1).scores[0] == pytest.approx(0.76)


def test_aligned_reverses_lines_and_rotates_rings() -> None:
    line = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    np.testing.assert_array_equal(aligned(line, line[::-1], closed=False), line)
    ring = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    shifted = np.roll(ring[::-1], 1, axis=0) + 0.05
    np.testing.assert_allclose(aligned(ring, shifted, closed=True), ring + 0.05)
