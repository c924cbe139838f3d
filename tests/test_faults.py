"""Faults over real processes on loopback (benchmarks/faults.py injects them): an RSU killed and
restarted, the router killed and restarted, the link blacked out and lossy, the vehicle killed.
The vehicle produces every frame through all of them, falls back to its own camera, and fuses
again once the RSU is back."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.faults import FRAMES, lossy_link, make_drive, router_restart, rsu_restart, vehicle_kill


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    return make_drive(tmp_path_factory.mktemp("fault_drive"))


def test_a_killed_rsu_is_left_and_fused_again_within_a_second_of_its_restart(
    drive: tuple[Path, str], tmp_path: Path
) -> None:
    # the full profile: its map memory carries the earlier maps across the RSU's loss
    got = rsu_restart(*drive, tmp_path, profile="full")
    assert got["vehicle_exit"] == 0 and got["frames"] == FRAMES, "one map per frame, RSU or not"
    assert got["report"]["profile"] == "full" and got["report"]["pipeline"]["memory"]["decay"] == 0.8
    assert got["fused_before"] > 0 and got["fused_after"] > 0, got
    assert got["first_fused_seq"] < 5 and got["refused_s"] <= 1.0, got  # its seq started from 0
    # vehicle-only from the staleness budget after the kill until the restarted RSU's first message
    assert got["fallback_frames"] > 0 and got["fallback_fused"] == 0, got


def test_both_sides_reconnect_by_themselves_after_a_router_restart(
    drive: tuple[Path, str], tmp_path: Path
) -> None:
    got = router_restart(*drive, tmp_path)
    assert got["vehicle_exit"] == 0 and got["rsu_exit"] == 0, "neither was restarted"
    assert got["frames"] == FRAMES
    assert got["refused_s"] is not None and got["refused_s"] <= 2.0, got


def test_a_killed_vehicle_leaves_frames_a_report_can_be_rebuilt_from(
    drive: tuple[Path, str], tmp_path: Path
) -> None:
    got = vehicle_kill(*drive, tmp_path)
    finished = got["finished"]
    assert 6 <= finished < FRAMES and not got["own_report"]
    assert got["report_exit"] == 0, got["report_error"]
    report = got["report"]
    assert report["frames"] == finished and report["accuracy"]["frames"] == finished
    assert report["fps"]["compute"] > 0 and report["latency_ms"]["p50"] > 0
    tokens = {json.loads(line)["token"] for line in got["lines"][:finished]}
    assert got["map"]["features"] and {f["properties"]["token"] for f in got["map"]["features"]} <= tokens


@pytest.mark.slow  # 40 s: benchmarks/bench_trust.py records it at every loss rate
def test_a_blackout_and_a_lossy_link_never_cost_a_frame_nor_fall_below_vehicle_only(
    drive: tuple[Path, str], tmp_path: Path
) -> None:
    # 10% of each message's fragments lost, and nothing at all for 5 s from 1 s into the drive
    got = lossy_link(*drive, tmp_path, loss=0.1, blackout=(1.0, 5.0))
    assert got["exit_codes"] == [0, 0, 0] and got["frames"] == [FRAMES, FRAMES]
    # nothing fused once the last message before the blackout is older than the staleness budget
    assert not [t for t in got["fused_at_s"] if 1.3 < t < 6.0], got["fused_at_s"]
    assert got["mAP"] >= got["vehicle_only_mAP"] - 1.0, got
