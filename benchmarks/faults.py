"""Faults injected into a running deployment of real processes on loopback, and what they cost.

Each function starts a router, an RSU and a vehicle by hand, as an operator would (signed, as
`v2i launch` runs them), injects one fault and returns what the vehicle's frames.jsonl says about
it: how long it went without the RSU, how soon it fused again. tests/test_faults.py asserts the
goals on these figures; benchmarks/bench_trust.py records them.

The drive is 8 s at 5 Hz from 45 m before the stop line, replayed at 0.4x (a frame every 0.5 s of
wall time), so that an RSU and a vehicle sharing 2 cores both keep up and a restarted RSU (about
7 s to load beside a running vehicle) is back while the ego is still in its grid.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import time
from pathlib import Path

from benchmarks.drive import make_pass
from shared.data.loader import V2IDataset
from shared.data.replay import now_us
from shared.launch import ROUTER_START_S, RsuSpec, Scenario, VehicleSpec, cli, launch, rsu_ids, wait_listening
from shared.wire.trust import generate_rsu_key

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny-vi.pt"
FRAMES = 40  # the ego is in the RSU's grid from frame 4 on
SPEED = 0.4
# the RSU's previous frame (0.5 s old on the wall clock) is fused while the current one is on its
# way: 600 ms of wall time, 240 of the drive's at 0.4x
STALENESS_MS = 240
START_IN_S = 15  # RSU and vehicle load their models by then


def make_drive(out: Path) -> tuple[Path, str]:
    """Unseen intersections (seed 303), one drive through one of them at 5 Hz: (dataset, its drive)."""
    return make_pass(out, FRAMES, stride=2)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Deployment:
    """A router, an RSU and a vehicle (async, the shipped tiny-vi.pt), each a process of its own."""

    def __init__(self, data: Path, sequence: str, folder: Path) -> None:
        self.data, self.sequence, self.folder = data, sequence, folder
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.start_us = now_us() + START_IN_S * 1_000_000
        self.key, self.trust = folder / "keys" / "rsu.key.pem", folder / "keys" / "trust-store.yaml"
        generate_rsu_key(rsu_ids(V2IDataset(data), [sequence])[sequence], self.key, self.trust, ["demo"], 1)
        self.common = ["--data", data, "--checkpoint", CHECKPOINT, "--connect", self.endpoint, "--sequence"]
        self.common += [sequence, "--start-wall-us", self.start_us, "--speed", SPEED]
        self.procs: list[subprocess.Popen] = []
        self.out = folder / "vehicle"

    def spawn(self, *argv: object) -> subprocess.Popen:
        """Started, its output in FOLDER/<its command><n>.log."""
        with (self.folder / f"{argv[0]}{len(self.procs)}.log").open("w") as log:
            proc = subprocess.Popen(cli(*argv), stdout=log, stderr=subprocess.STDOUT)
        self.procs.append(proc)
        return proc

    def router(self) -> subprocess.Popen:
        """Started and listening (it accepts a connection)."""
        proc = self.spawn("router", "--listen", self.endpoint)
        if not wait_listening(self.port, proc, ROUTER_START_S):
            raise RuntimeError(f"the router on {self.endpoint} never listened")
        return proc

    def rsu(self) -> subprocess.Popen:
        """Its stats (shared by ``--stats``) go to FOLDER/rsu<n>.json."""
        return self.spawn(
            "rsu", *self.common, "--key", self.key, "--stats", self.folder / f"rsu{len(self.procs)}.json"
        )

    def vehicle(self, profile: str = "default") -> subprocess.Popen:
        flags = ["--trust-store", self.trust, "--sync", "async", "--staleness-ms", STALENESS_MS]
        return self.spawn("vehicle", *self.common, *flags, "--profile", profile, "--out", self.out)

    def wait_frames(self, n: int, timeout_s: float = 60) -> None:
        path, deadline = self.out / "frames.jsonl", time.time() + timeout_s
        while time.time() < deadline and (not path.is_file() or len(path.read_text().splitlines()) < n):
            time.sleep(0.02)

    def frames(self) -> list[dict]:
        return [json.loads(line) for line in (self.out / "frames.jsonl").read_text().splitlines()]

    def captured_us(self, frame: dict, first: dict) -> int:
        """When ``frame``'s front camera fired (wall clock); ``first``: the drive's first frame."""
        return self.start_us + int((frame["ts_us"] - first["ts_us"]) / SPEED)

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)


def rsu_restart(data: Path, sequence: str, folder: Path, profile: str = "default") -> dict:
    """The RSU SIGKILLed after 8 frames and started again at once with the same command (its seq
    from 0), the vehicle running ``profile``: frames, vehicle_exit, report (the vehicle's),
    fused_before / fused_after (the kill), refused_s (from the restarted RSU's first message
    leaving it to the capture of the first frame that fuses the restarted RSU), fallback_frames
    (frames from the staleness budget after the kill to that message; fallback_fused of them
    fused anything)."""
    d = Deployment(data, sequence, folder)
    try:
        d.router()
        d.rsu()
        vehicle = d.vehicle(profile)
        d.wait_frames(8)
        d.procs[1].send_signal(signal.SIGKILL)
        killed_us = now_us()
        restarted = d.rsu()
        code = vehicle.wait(timeout=120)
        restarted.wait(timeout=30)
    finally:
        d.stop()
    stats = d.folder / f"rsu{d.procs.index(restarted)}.json"
    first_message_us = json.loads(stats.read_text())["first_sent_us"] if stats.is_file() else None
    got = d.frames()
    fused_at = {id(f): d.captured_us(f, got[0]) - int(f["rsu"]["age_ms"] * 1e3) for f in got if f["rsu"]}
    after = [f for f in got if f["rsu"] and fused_at[id(f)] > killed_us]
    result = {
        "frames": len(got),
        "vehicle_exit": code,
        "report": json.loads((d.out / "report.json").read_text()) if code == 0 else None,
        "fused_before": sum(1 for f in got if f["rsu"] and fused_at[id(f)] < killed_us),
        "fused_after": len(after),
        "refused_s": None,
    }
    if after and first_message_us is not None:
        result["refused_s"] = round((d.captured_us(after[0], got[0]) - first_message_us) / 1e6, 3)
        result["first_fused_seq"] = after[0]["rsu"]["seq"]
        budget_us = STALENESS_MS / SPEED * 1e3  # on the wall clock
        gap = [f for f in got if killed_us + budget_us < d.captured_us(f, got[0]) < first_message_us]
        result["fallback_frames"] = len(gap)
        result["fallback_fused"] = sum(1 for f in gap if f["rsu"])
    return result


def router_restart(data: Path, sequence: str, folder: Path, down_s: float = 2.0) -> dict:
    """The router SIGKILLed after 8 frames and started again ``down_s`` later on the same port:
    frames, rsu_exit / vehicle_exit (neither restarted), refused_s (from the router listening
    again to the first frame that fuses)."""
    d = Deployment(data, sequence, folder)
    try:
        router = d.router()
        rsu, vehicle = d.rsu(), d.vehicle()
        d.wait_frames(8)
        router.send_signal(signal.SIGKILL)
        router.wait(timeout=10)
        time.sleep(down_s)
        d.router()
        back_us = now_us()
        codes = vehicle.wait(timeout=120), rsu.wait(timeout=30)
    finally:
        d.stop()
    got = d.frames()
    first = next((f for f in got if d.captured_us(f, got[0]) > back_us and f["rsu"]), None)
    refused = None if first is None else round((d.captured_us(first, got[0]) - back_us) / 1e6, 3)
    return {"frames": len(got), "vehicle_exit": codes[0], "rsu_exit": codes[1], "refused_s": refused}


def vehicle_kill(data: Path, sequence: str, folder: Path, after_frames: int = 6) -> dict:
    """A vehicle-only vehicle SIGKILLed after ``after_frames`` frames, then `v2i report` on what it
    left: lines (in frames.jsonl), finished (whole lines), report_exit, the rebuilt report and map."""
    out = folder / "vehicle"
    argv = ["--data", data, "--checkpoint", CHECKPOINT, "--sequence", sequence, "--no-rsu", "--out", out]
    vehicle = subprocess.Popen(cli("vehicle", *argv), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    path = out / "frames.jsonl"
    try:
        deadline = time.time() + 60
        while time.time() < deadline and (
            not path.is_file() or len(path.read_text().splitlines()) < after_frames
        ):
            time.sleep(0.01)
        vehicle.send_signal(signal.SIGKILL)
        vehicle.wait(timeout=10)
    finally:
        if vehicle.poll() is None:
            vehicle.kill()
    lines = path.read_text().splitlines()
    rebuilt = subprocess.run(cli("report", path, "--data", data), capture_output=True, text=True, timeout=120)
    report = out / "report.rebuilt.json"
    return {
        "lines": lines,
        "finished": sum(1 for line in lines if line.endswith("}")),
        "own_report": (out / "report.json").exists(),
        "report_exit": rebuilt.returncode,
        "report_error": rebuilt.stderr.strip()[-500:],
        "report": json.loads(report.read_text()) if report.is_file() else None,
        "map": json.loads((out / "map.rebuilt.geojson").read_text()) if report.is_file() else None,
    }


def lossy_link(
    data: Path, sequence: str, folder: Path, loss: float, blackout: tuple[float, float] | None = None
) -> dict:
    """One launch: an RSU on dsrc-6mbps with ``loss`` per fragment (and the link down for
    ``blackout`` = (start, duration) seconds of the drive), a V&I vehicle and a vehicle-only one
    beside it on the same drive: exit_codes, frames (each vehicle's), fused, the fused frames'
    drive times, mAP and the vehicle-only mAP."""
    link = RsuSpec(sequence=sequence, link="dsrc-6mbps", link_loss=loss, blackout=blackout)
    scenario = Scenario(
        name="lossy",
        data=data,
        checkpoint=CHECKPOINT,
        port=free_port(),
        start_delay_s=START_IN_S,
        timeout_s=150,
        speed=SPEED,
        rsus=[link],
        vehicles=[
            VehicleSpec(sequence=sequence, sync="async", staleness_ms=STALENESS_MS),
            VehicleSpec(sequence=sequence, use_rsu=False),
        ],
    )
    summary = launch(scenario, folder)
    vi, alone = summary["vehicles"]
    got = [json.loads(line) for line in (folder / "vehicle0" / "frames.jsonl").read_text().splitlines()]
    return {
        "loss": loss,
        "blackout": blackout,
        "exit_codes": summary["exit_codes"],
        "frames": [vi.get("frames"), alone.get("frames")],
        "fused": vi["frames_with_rsu"],
        "fused_at_s": [round((f["ts_us"] - got[0]["ts_us"]) / 1e6, 2) for f in got if f["rsu"]],
        "mAP": round(vi["accuracy"]["mAP"], 2),
        "vehicle_only_mAP": round(alone["accuracy"]["mAP"], 2),
    }
