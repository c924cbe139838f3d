"""Map memory: earlier predictions carried into later frames with the ego motion."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from shared.cli import build_parser, main
from shared.data.loader import V2IDataset
from shared.geometry.bev import BevGrid
from shared.geometry.pose import Pose
from shared.launch import VehicleSpec, vehicle_command
from shared.map_elements import MapElement, transform_elements
from shared.map_memory import MapMemory, MapMemoryConfig, aligned, with_memory
from shared.metrics.chamfer_ap import FrameVectors
from shared.services import vehicle_config
from shared.training.evaluate import run_evaluation
from shared.training.train import train
from tests.test_training import tiny_cfg
from vehicle_client.service import with_remembered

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


def test_with_memory_steps_each_drive_in_frame_order_and_keeps_the_file_order() -> None:
    seen = FrameVectors("a_f0", [stop_line_seen_from(0.0)], np.array([0.8]))
    later = FrameVectors("a_f1", [], np.zeros(0))
    other_drive = FrameVectors("b_f0", [], np.zeros(0))
    frames = [later, other_drive, seen]  # not in drive order
    drives = [("a", 1, ego_at(10.0)), ("b", 0, ego_at(10.0)), ("a", 0, ego_at(0.0))]
    out = with_memory(frames, drives, MapMemoryConfig(decay=0.5), BEV)
    assert [f.token for f in out] == ["a_f1", "b_f0", "a_f0"]
    assert len(out[0].elements) == 1 and out[1].elements == []  # another drive starts empty
    assert out[2].scores.tolist() == [0.8]


def test_evaluate_rejects_a_bad_decay_in_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["evaluate", "--checkpoint", "x.pt", "--data", "d", "--memory", "1.5"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "--memory" in err and "1.5" in err and "\n" not in err


def test_evaluate_with_memory_adds_to_later_frames_of_a_drive(small_dataset: Path, tmp_path: Path) -> None:
    ckpt = train(tiny_cfg(), small_dataset, tmp_path / "run", max_steps=1, progress=False)
    plain = run_evaluation(ckpt, small_dataset, "vi", tmp_path / "plain", pictures=0, progress=False)
    cfg = MapMemoryConfig(decay=0.8, merge_m=0.0, min_score=0.0)
    kept = run_evaluation(ckpt, small_dataset, "vi", tmp_path / "mem", pictures=0, progress=False, memory=cfg)
    assert kept["memory"] == cfg.model_dump(mode="json") and "memory" not in plain
    counts = {}
    for run in ("plain", "mem"):
        frames = json.loads((tmp_path / run / "predictions.json").read_text())["frames"]
        counts[run] = [len(f["vectors"]) for f in frames]
    frames = [s for s in V2IDataset(small_dataset, split="val")]
    firsts = [
        i for i, s in enumerate(frames) if s.frame == min(f.frame for f in frames if f.sequence == s.sequence)
    ]
    later = [i for i in range(len(frames)) if i not in firsts]
    assert later, "the small dataset's val split has a drive of several frames"
    assert all(counts["mem"][i] == counts["plain"][i] for i in firsts)
    assert all(counts["mem"][i] > counts["plain"][i] for i in later)


def test_the_vehicle_carries_its_predictions_with_its_own_poses(small_dataset: Path) -> None:
    samples = [s for s in V2IDataset(small_dataset, split="val")]
    first, second = sorted((s for s in samples if s.sequence == samples[0].sequence), key=lambda s: s.frame)[
        :2
    ]
    memory = MapMemory(MapMemoryConfig(decay=0.5, merge_m=1.0), first.bev)
    ahead = MapElement("stop_line", np.array([[8.0, -1.0], [8.0, 1.0]]))
    assert with_remembered(memory, first, [(ahead, 0.9)]) == [(ahead, 0.9)]
    ((carried, score),) = with_remembered(memory, second, [])
    expected = transform_elements([ahead], second.ego_pose.inverse() @ first.ego_pose)[0]
    np.testing.assert_allclose(carried.points, expected.points, atol=1e-9)
    assert type(score) is float and score == pytest.approx(0.45)


def test_vehicle_command_line_takes_the_memory(capsys: pytest.CaptureFixture[str]) -> None:
    base = ["vehicle", "--data", "d", "--checkpoint", "c.pt"]
    assert vehicle_config(build_parser().parse_args(base)).memory is None
    cfg = vehicle_config(build_parser().parse_args([*base, "--memory", "0.8", "--memory-merge-m", "2"]))
    assert cfg.memory == MapMemoryConfig(decay=0.8, merge_m=2.0)
    more = [*base, "--memory", "0.8", "--memory-confirm", "0", "--memory-fuse", "0.25"]
    assert vehicle_config(build_parser().parse_args(more)).memory == MapMemoryConfig(
        decay=0.8, confirm=0, fuse=0.25
    )
    assert main([*base, "--memory", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: v2i vehicle: --memory") and "\n" not in err
    assert main([*base, "--memory", "0.8", "--memory-confirm", "2"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--memory-confirm" in err and "\n" not in err
    assert main([*base, "--memory-fuse", "0.5"]) == 2  # without --memory the memory is off
    err = capsys.readouterr().err.strip()
    assert "--memory-fuse" in err and "only with --memory" in err and "\n" not in err


def test_a_scenario_vehicle_passes_its_memory_on(tmp_path: Path) -> None:
    common: list[object] = ["--data", "d", "--checkpoint", "c"]
    argv = vehicle_command(VehicleSpec(sequence="s", memory=0.7), common, tmp_path / "vehicle")
    assert vehicle_config(build_parser().parse_args(argv[3:])).memory == MapMemoryConfig(decay=0.7)
    argv = vehicle_command(VehicleSpec(sequence="s"), common, tmp_path / "vehicle")
    assert vehicle_config(build_parser().parse_args(argv[3:])).memory is None
    with pytest.raises(ValidationError, match="memory"):  # refused at the scenario, not in the vehicle
        VehicleSpec(sequence="s", memory=1.5)
    spec = VehicleSpec(sequence="s", memory=0.8, memory_confirm=0.0, memory_fuse=0.25)
    argv = vehicle_command(spec, common, tmp_path / "vehicle")
    expected = MapMemoryConfig(decay=0.8, confirm=0.0, fuse=0.25)
    assert vehicle_config(build_parser().parse_args(argv[3:])).memory == expected
    with pytest.raises(ValidationError, match="only with memory"):
        VehicleSpec(sequence="s", memory_fuse=0.5)
