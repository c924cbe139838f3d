"""The scale benchmark run small, for real: routers, replaying RSUs and listening vehicles as
processes on loopback (benchmarks/bench_scale.py --quick): one router with 1 RSU and 2 vehicles,
then 2 meshed routers with an RSU each and 2 vehicles crossing from one region to the other."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.bench_scale import run
from shared.wire.recording import read_recording


@pytest.fixture(scope="module")
def result(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    folder = tmp_path_factory.mktemp("scale")
    return run(folder, quick=True, duration_s=3.0, rate_hz=None, frames=1), folder


def test_one_router_delivers_every_message_through_the_real_gate(result: tuple[dict, Path]) -> None:
    out, folder = result
    (row,) = out["rows"]
    assert (row["routers"], row["rsus"], row["vehicles"]) == (1, 1, 2)
    assert row["published"] >= 5  # 3 s at the drive's 2 Hz
    assert row["due"] == 2 * row["published"]  # both vehicles subscribed all along
    assert row["loss"] <= 0.05
    assert row["rejected"] == {}  # every message signed, fresh, its meta verified: the gate took all
    assert 0 < row["latency_ms"]["p50"] < 200
    # the RSU sent each message once (plus Zenoh's framing), not once per vehicle
    (uplink,), (published,) = row["rsu_uplink_bytes"], row["rsu_published_bytes"]
    edge = out["message_bytes"] * 1.1  # a message stamped in the window may leave just after it
    assert published - edge <= uplink < 1.5 * published
    assert out["message_bytes"] == round(read_recording(folder / "rsu.rec").mean_bytes())


def test_vehicles_crossing_receive_over_both_meshed_routers(result: tuple[dict, Path]) -> None:
    (row,) = result[0]["mesh"]["rows"]
    assert (row["routers"], row["rsus"], row["vehicles"]) == (2, 2, 2)
    assert row["delivered"] > 0 and row["loss"] <= 0.05
    assert row["rejected"] == {}
    # each vehicle was in the other router's region for half the window
    assert row["delivered_across_mesh"] >= 2
    assert row["delivered_across_mesh"] < row["delivered"]
