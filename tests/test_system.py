"""The system end to end: router, RSU and vehicles as real processes over Zenoh on loopback,
with the shipped tiny checkpoint on intersections it never saw."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from shared.cli import build_parser
from shared.data.loader import V2IDataset
from shared.data.replay import now_us
from shared.data.synthetic.config import load_config
from shared.data.synthetic.generate import generate
from shared.launch import RsuSpec, Scenario, VehicleSpec, cli, launch, read_report
from shared.metrics.report import rsu_warning
from shared.services import vehicle_config
from shared.transport import region_wildcard
from shared.transport.session import TransportConfigError, deploy_config, open_session
from shared.wire import CodecSpec, decode_message

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny-vi.pt"
SEQUENCE = "int000_d000"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def unseen(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Fresh intersections (another seed than training), one 12-frame drive each."""
    out = tmp_path_factory.mktemp("unseen")
    cfg = load_config("demo", seed=202, frames_per_sequence=12, train_samples=36, val_samples=12)
    generate(cfg, out, workers=1, progress=False)
    return out


def frames(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_rsu_features_raise_map_accuracy(unseen: Path, tmp_path: Path) -> None:
    scenario = Scenario(
        name="vi-vs-v",
        data=unseen,
        checkpoint=CHECKPOINT,
        port=free_port(),
        start_delay_s=20,  # every process up (models loaded, RSU heard) before the first frame on 2 cores
        timeout_s=120,
        # 5g: no loss, 23.5 ms latency + jitter, so the emulated link's receiving end holds
        # every message the loopback hop delivers early
        rsus=[RsuSpec(sequence=SEQUENCE, link="5g", codec=CodecSpec(quant="fp16", compression="zstd"))],
        vehicles=[
            # sync, with time to wait: the first frame too must find the RSU alive and wait for it
            VehicleSpec(sequence=SEQUENCE, sync="sync", deadline_ms=2000),
            VehicleSpec(sequence=SEQUENCE, use_rsu=False),
        ],
    )
    summary = launch(scenario, tmp_path)
    assert summary["exit_codes"] == [0, 0, 0], (tmp_path / "vehicle0.log").read_text()[-2000:]
    vi, v = summary["vehicles"]
    assert vi["frames"] == v["frames"] == 12
    rsu = summary["rsus"][0]
    assert rsu["published"] >= 8
    # every frame handed to the link was published by the time the drive ended
    assert rsu["scheduled"] == rsu["published"] and rsu["publish_errors"] == rsu["unsent"] == 0
    said = f"{rsu['published']} of 12 frames published ({rsu['lost_on_link']} lost on the link"
    assert said in (tmp_path / "rsu0.log").read_text()  # the RSU's own last word
    assert vi["rsu_messages"]["used"] >= 8 and v["rsu_messages"]["received"] == 0
    assert vi["signed"] and vi["rsu_messages"]["rejected"] == {}  # launch signs every message
    # the shipped refiners read the RSU's ground tile: one a second went through the same link,
    # and every frame after the first tile's arrival read it; the vehicle-only run reads none
    assert rsu["tiles_published"] >= 1 and rsu["tiles_scheduled"] == rsu["tiles_published"]
    assert rsu["tile_bytes"]["p50"] > 5000 and rsu["tiles_unrendered"] == rsu["tiles_publish_errors"] == 0
    tiles = vi["tiles"]
    assert tiles["rejected"] == {} and tiles["used"] >= 8 and tiles["bytes"] > 5000 and v["tiles"] is None
    assert frames(tmp_path / "vehicle0" / "frames.jsonl")[0]["rsu"] is not None, "the first frame fused"
    assert vi["bandwidth"]["bytes_per_message"] > 1000
    assert vi["accuracy"]["mAP"] > v["accuracy"]["mAP"], (vi["accuracy"]["mAP"], v["accuracy"]["mAP"])
    for key in ("fps", "latency_ms", "bandwidth", "rsu_messages", "feature_age_ms", "accuracy"):
        assert key in vi
    # the link stage follows the radio model: never under latency + serialization (the real
    # hop runs inside it), and each fused message was held to its stamped arrival
    serialization_ms = vi["bandwidth"]["bytes_per_message"] * 8 / 100e6 * 1e3
    link = vi["latency_ms"]["stages"]["link"]
    assert link["p50"] >= 23.5 + serialization_ms - 0.5, link
    emulation = vi["link_emulation"]
    # a message whose real hop outlasted its emulated latency is handed on at once (overdue)
    held = emulation["held"] + emulation.get("overdue", 0)
    assert held >= vi["rsu_messages"]["used"] and emulation["hold_ms"]["p50"] > 5
    assert 0 < emulation["transport_ms"]["p50"] < emulation["model_ms"]["p50"]  # the real hop, inside
    assert link["p50"] >= emulation["model_ms"]["p50"] - 0.1  # never before the model's delivery
    assert "held" not in v.get("link_emulation", {})  # a vehicle-only run has no link to hold for


def client_of(endpoint: str, wait_s: float = 30.0) -> zenoh.Session:
    """A client session of the router at ``endpoint``, once that router process listens."""
    deadline = time.time() + wait_s
    while True:
        try:
            return open_session(deploy_config("vehicle"), connect=[endpoint])
        except TransportConfigError:
            if time.time() > deadline:
                raise
            time.sleep(0.2)


def test_the_rsu_heartbeat_runs_on_a_timer_not_on_its_frames(unseen: Path, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rsu_args = ["--data", unseen, "--checkpoint", CHECKPOINT, "--connect", endpoint, "--sequence", SEQUENCE]
    rsu_args += ["--heartbeat-s", "0.25", "--stats", tmp_path / "rsu.json"]
    beats: list = []
    router = subprocess.Popen(cli("router", "--listen", endpoint), stdout=subprocess.DEVNULL)
    try:
        with client_of(endpoint) as session:
            sub = session.declare_subscriber(
                region_wildcard("demo", "heartbeat"),
                lambda s: beats.append(decode_message(s.payload.to_bytes()).header),
            )
            start = now_us() + 12_000_000  # loaded in a few seconds, the RSU then waits: still beating
            rsu = subprocess.run(
                cli("rsu", *rsu_args, "--start-wall-us", start), capture_output=True, text=True, timeout=90
            )
            time.sleep(0.5)  # the last beat's way through the router
            sub.undeclare()
    finally:
        router.kill()
        router.wait(timeout=10)
    assert rsu.returncode == 0, rsu.stderr[-2000:]
    stats = json.loads((tmp_path / "rsu.json").read_text())
    states = [b.status for b in beats]
    # beats while it waited for its first frame, then ok as frames go out, and a last word
    assert states[0] == "starting" and "ok" in states and states[-1] == "stopped", states
    assert states.count("starting") >= 8, "4 a second while it waits, not one a frame"
    assert len(beats) == stats["heartbeats"] and stats["published"] == 12
    assert beats[-1].seq == 11 and beats[-1].stats["published"] == 12.0
    assert all(b.rsu_id == beats[0].rsu_id for b in beats)


def test_vehicle_command_line_maps_to_its_config() -> None:
    base = ["vehicle", "--data", "d", "--checkpoint", "c.pt"]
    default = vehicle_config(build_parser().parse_args(base))
    assert default.link_stamps and default.use_rsu and default.sync == "sync"
    cfg = vehicle_config(
        build_parser().parse_args([*base, "--ignore-link-stamps", "--no-rsu", "--sync", "async"])
    )
    assert not cfg.link_stamps and not cfg.use_rsu and cfg.sync == "async"


def test_launch_never_passes_an_earlier_runs_report_off_as_this_ones(tmp_path: Path) -> None:
    report = tmp_path / "rsu0.json"
    report.write_text(json.dumps({"published": 16}))
    started = time.time() + 1.0  # this run started after the file was written
    log = tmp_path / "rsu0.log"
    log.write_text("loading\nerror: v2i rsu: no samples in sequence 'x'\n")
    error = read_report(report, started, log)["error"]
    said = "v2i rsu: no samples in sequence 'x'"
    assert error == f"no report from this run ({report} is from an earlier one): {said}"
    assert report.read_text() == '{"published": 16}'  # left as it was
    assert read_report(report, started - 60) == {"published": 16}
    missing = tmp_path / "none.json"
    assert read_report(missing, started) == {"error": f"no report from this run: no {missing}"}


def test_a_vi_run_that_fused_nothing_says_why() -> None:
    def report(received: int, used: int, stale: int, use_rsu: bool = True) -> dict:
        counts = {"received": received, "used": used, "stale": stale, "rejected": {"bad_shape": 1}}
        return {"use_rsu": use_rsu, "rsu_messages": counts}

    assert rsu_warning(report(12, 8, 4)) is None and rsu_warning(report(0, 0, 0, use_rsu=False)) is None
    assert rsu_warning(report(0, 0, 0)).startswith("no RSU message arrived")
    late = rsu_warning(report(11, 0, 11))
    assert late.startswith("none of the 11 RSU messages that arrived was fused (11 not matched: too late")
    assert "1 rejected): the map is vehicle-only" in late


def test_the_vehicle_skips_an_unreadable_camera_frame_and_counts_it(unseen: Path, tmp_path: Path) -> None:
    data = tmp_path / "data"
    shutil.copytree(unseen, data)
    (data / "images" / f"{SEQUENCE}_f002_front.jpg").write_bytes(b"not a jpeg")
    run = subprocess.run(
        cli("vehicle", "--data", data, "--checkpoint", CHECKPOINT, "--sequence", SEQUENCE)
        + ["--no-rsu", "--speed", "0", "--out", tmp_path / "out"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert f"frame {SEQUENCE}_f002 skipped: " in run.stdout and "cannot be decoded" in run.stdout
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["frames"] == 11 and report["frame_errors"] == 1
    assert len(frames(tmp_path / "out" / "frames.jsonl")) == 11
    # the skipped frame's GT still counts, as missed
    scored = sum(c["num_gt"] for c in report["accuracy"]["classes"].values())
    assert scored == sum(len(s.gt) for s in V2IDataset(data) if s.sequence == SEQUENCE)
