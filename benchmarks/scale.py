"""Many RSUs and vehicles on one machine: routers, replaying RSUs (roadside_unit/replay.py) and
listening vehicles (vehicle_client/listener.py), each a process of its own, and what one cell of
them measures. benchmarks/bench_scale.py runs the cells; tests/test_scale.py runs two small ones.

A cell starts its RSUs (each on its router, their phases spread over the period) and its vehicles
(each ready once every RSU of its regions has a verified meta), and only then measures, for
``duration_s``: what the RSUs sent in that window, what each vehicle decoded of it, the routers'
CPU time (/proc/<pid>/stat) and each RSU's uplink: the bytes its TCP sockets sent (tcp_info, via
``ss``). Its ``wchar`` (/proc/<pid>/io) is recorded beside it but stays near 0: the kernel counts
write(2) and the like there, and Zenoh's I/O threads send with sendmsg, which it does not. A
crossing cell sends SIGUSR1 to every vehicle halfway: each goes on to its next region. Startup
costs nothing in the numbers.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from benchmarks.faults import free_port
from shared.data.replay import now_us
from shared.launch import cli, last_error, stop_all
from shared.wire.trust import generate_rsu_key

READY_S = 90.0  # the most a cell waits for its processes to be up (16 of them start on 2 cores)
DRAIN_S = 0.5  # after the window: the messages sent at its end arrive before the vehicles stop
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class RsuPlan:
    rsu_id: str
    region: str
    router: int  # index into the cell's routers


@dataclass(frozen=True)
class VehiclePlan:
    regions: tuple[str, ...]  # the first from the start; the next after the crossing
    router: int


@dataclass
class Bench:
    """The files every cell shares: the recording, the keys and trust store, the logs."""

    folder: Path
    recording: Path
    keys: dict[str, Path] = field(default_factory=dict)
    routers: list[tuple[subprocess.Popen, str]] = field(default_factory=list)  # (process, endpoint)

    @property
    def trust(self) -> Path:
        return self.folder / "keys" / "trust-store.yaml"

    def key(self, rsu: RsuPlan) -> Path:
        """The RSU's key (made on first use, valid for a day in its region, in the trust store)."""
        if rsu.rsu_id not in self.keys:
            path = self.folder / "keys" / f"{rsu.rsu_id}.key.pem"
            generate_rsu_key(rsu.rsu_id, path, self.trust, [rsu.region], valid_days=1)
            self.keys[rsu.rsu_id] = path
        return self.keys[rsu.rsu_id]

    def spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        """``argv`` started, its output in FOLDER/<name>.log."""
        path = self.folder / f"{name}.log"
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w") as log:
            return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT)

    def start_routers(self, n: int, wait: bool = True) -> None:
        """Up to ``n`` routers on free loopback ports, each after the first meshed to the first;
        ``wait``: until each listens (else ``wait_routers`` later: they boot meanwhile)."""
        while len(self.routers) < n:
            port = free_port()
            endpoint = f"tcp/127.0.0.1:{port}"
            mesh = ["--connect", self.routers[0][1]] if self.routers else []
            proc = self.spawn(f"router{len(self.routers)}", cli("router", "--listen", endpoint, *mesh))
            self.routers.append((proc, endpoint))
        if wait:
            self.wait_routers()

    def wait_routers(self) -> None:
        for i, (proc, endpoint) in enumerate(self.routers):
            wait_listening(proc, endpoint, self.folder / f"router{i}.log")

    def close(self) -> None:
        stop_all([proc for proc, _ in self.routers])
        self.routers.clear()


def wait_listening(proc: subprocess.Popen, endpoint: str, log: Path) -> None:
    port, deadline = int(endpoint.rsplit(":", 1)[1]), time.time() + READY_S
    while time.time() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"router on {endpoint} exited: {last_error(log) or log.read_text()[-300:]}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"the router on {endpoint} never listened")


def wait_ready(procs: dict[str, subprocess.Popen], folder: Path) -> None:
    """Until each process printed ``ready`` in its log; one that exits first is an error."""
    deadline, waiting = time.time() + READY_S, dict(procs)
    while waiting and time.time() < deadline:
        for name, proc in list(waiting.items()):
            log = folder / f"{name}.log"
            if "ready" in log.read_text(errors="replace").split():
                del waiting[name]
            elif proc.poll() is not None:
                raise RuntimeError(f"{name} exited: {last_error(log) or log.read_text()[-300:]}")
        time.sleep(0.05)
    if waiting:
        raise RuntimeError(f"not ready after {READY_S:g} s: {', '.join(waiting)}")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds the process has used (/proc/<pid>/stat fields 14 and 15)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def bytes_sent(pids: list[int]) -> list[int]:
    """Bytes each process's TCP sockets have sent (the kernel's tcp_info ``bytes_sent``, as
    ``ss -tinp`` shows it): what Zenoh's I/O threads send goes through sendmsg, which the
    process's ``wchar`` does not count."""
    out = subprocess.run(["ss", "-tinpH"], capture_output=True, text=True, check=True).stdout
    sent: dict[int, int] = {}
    owners: list[int] = []
    for line in out.splitlines():
        if "users:((" in line:  # a socket; its tcp_info follows on the next, indented line
            owners = [int(pid) for pid in re.findall(r"pid=(\d+)", line)]
            continue
        count = re.search(r"\bbytes_sent:(\d+)", line)
        for pid in owners:
            sent[pid] = sent.get(pid, 0) + (int(count.group(1)) if count else 0)
        owners = []
    return [sent.get(pid, 0) for pid in pids]


def wchar(pid: int) -> int:
    """Bytes the process has written through syscalls, sockets included (/proc/<pid>/io)."""
    for line in Path(f"/proc/{pid}/io").read_text().splitlines():
        if line.startswith("wchar:"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/{pid}/io has no wchar")


def rsu_argv(bench: Bench, rsu: RsuPlan, name: str, start_us: int, rate_hz: float | None) -> list[str]:
    argv = [sys.executable, "-m", "roadside_unit.replay", "--recording", str(bench.recording)]
    argv += ["--key", str(bench.key(rsu)), "--connect", bench.routers[rsu.router][1], "--region", rsu.region]
    argv += ["--rsu-id", rsu.rsu_id, "--start-wall-us", str(start_us), "--stay"]
    argv += ["--stats", str(bench.folder / f"{name}.json")]
    return argv + (["--rate-hz", str(rate_hz)] if rate_hz is not None else [])


def vehicle_argv(bench: Bench, vehicle: VehiclePlan, name: str, wait_rsus: int) -> list[str]:
    argv = [sys.executable, "-m", "vehicle_client.listener", "--recording", str(bench.recording)]
    argv += ["--trust-store", str(bench.trust), "--connect", bench.routers[vehicle.router][1]]
    argv += [arg for region in vehicle.regions for arg in ("--region", region)]
    return argv + ["--wait-rsus", str(wait_rsus), "--out", str(bench.folder / f"{name}.json")]


def run_cell(
    bench: Bench,
    name: str,
    rsus: list[RsuPlan],
    vehicles: list[VehiclePlan],
    duration_s: float,
    rate_hz: float,
    cross: bool = False,
) -> dict:
    """One cell named ``name`` (its files in that folder) on ``bench``'s routers (started
    before): its measurements (``measure``)."""
    start_us = now_us() + 2_000_000  # about when the RSUs are up (a later one starts at its next period)
    rsu_procs = {}
    for i, r in enumerate(rsus):
        argv = rsu_argv(bench, r, f"{name}/rsu{i}", spread(start_us, i, rsus, rate_hz), rate_hz)
        rsu_procs[f"{name}/rsu{i}"] = bench.spawn(f"{name}/rsu{i}", argv)
    vehicle_procs: dict[str, subprocess.Popen] = {}
    try:
        for i, v in enumerate(vehicles):  # started at once: each waits for its RSUs' metas
            n = sum(1 for r in rsus if r.region in v.regions)
            argv = vehicle_argv(bench, v, f"{name}/veh{i}", n)
            vehicle_procs[f"{name}/veh{i}"] = bench.spawn(f"{name}/veh{i}", argv)
        wait_ready({**rsu_procs, **vehicle_procs}, bench.folder)
        window_us = quiet_window(start_us, 1e6 / rate_hz / len(rsus), duration_s)
        window = observe(bench, list(rsu_procs.values()), list(vehicle_procs.values()), window_us, cross)
        time.sleep(DRAIN_S)
    finally:
        stop_all([*vehicle_procs.values(), *rsu_procs.values()])
    sent = [read_json(bench.folder / f"{name}.json") for name in rsu_procs]
    got = [read_json(bench.folder / f"{name}.json") for name in vehicle_procs]
    return measure(rsus, vehicles, sent, got, window)


def spread(start_us: int, i: int, rsus: list, rate_hz: float) -> int:
    """RSU ``i``'s first frame: the RSUs' phases spread over one period, as clocks never agree."""
    return start_us + int(i * 1e6 / rate_hz / len(rsus))


def quiet_window(start_us: int, slot_us: float, duration_s: float) -> tuple[int, int]:
    """A window of about ``duration_s`` whose ends fall halfway between two RSUs' sends (one every
    ``slot_us`` from ``start_us``, spread as ``spread`` does): no message is on its way out while
    the counters are read, so each RSU's bytes hold whole messages only."""
    k = math.ceil(((now_us() + 50_000 - start_us) / slot_us) - 0.5)
    first = start_us + (k + 0.5) * slot_us
    return int(first), int(first + max(1, round(duration_s * 1e6 / slot_us)) * slot_us)


def observe(
    bench: Bench,
    rsus: list[subprocess.Popen],
    vehicles: list[subprocess.Popen],
    window_us: tuple[int, int],
    cross: bool,
) -> dict:
    """The routers' CPU seconds and the RSUs' bytes sent and wchar at both ends of ``window_us``;
    with ``cross``, every vehicle is sent SIGUSR1 halfway."""

    def read_at(us: int) -> dict:
        time.sleep(max(0.0, (us - now_us()) / 1e6))
        return {
            "us": now_us(),
            "cpu": [cpu_s(p.pid) for p, _ in bench.routers],
            "sent": bytes_sent([p.pid for p in rsus]),
            "wchar": [wchar(p.pid) for p in rsus],
        }

    start, end = window_us
    first = read_at(start)
    if cross:
        time.sleep(max(0.0, (start + (end - start) // 2 - now_us()) / 1e6))
        for p in vehicles:
            p.send_signal(signal.SIGUSR1)
    return {"start": first, "end": read_at(end)}


def read_json(path: Path) -> dict:
    if not path.is_file():
        raise RuntimeError(f"{path} was not written (see {path.with_suffix('.log')})")
    return json.loads(path.read_text())


def expected(vehicle: dict, region: str, send_us: int) -> bool:
    """Whether the vehicle was in ``region`` when a message was sent: from subscribing to it
    until unsubscribing; while crossing (both subscribed), it is in the next one from halfway."""
    spans = vehicle["subscribed"]
    for i, (name, since, until) in enumerate(spans):
        if i + 1 < len(spans) and until is not None:
            until = (spans[i + 1][1] + until) // 2
        if i > 0 and spans[i - 1][2] is not None:
            since = (since + spans[i - 1][2]) // 2
        if name == region and since <= send_us and (until is None or send_us < until):
            return True
    return False


def measure(
    rsus: list[RsuPlan], vehicles: list[VehiclePlan], sent: list[dict], got: list[dict], window: dict
) -> dict:
    """Delivered / s, latency, loss, routers' CPU, each RSU's uplink over the window."""
    t0, t1 = window["start"]["us"], window["end"]["us"]
    wall_s = (t1 - t0) / 1e6
    region_of = {r.rsu_id: (r.region, r.router) for r in rsus}
    in_window = [
        (s["rsu_id"], seq, send_us, nbytes)
        for s in sent
        for seq, send_us, nbytes in s["sent"]
        if t0 <= send_us < t1
    ]
    due = delivered = across = 0
    latency: list[float] = []
    for plan, v in zip(vehicles, got, strict=True):
        heard = {(rsu, seq): (send, recv) for _, rsu, seq, send, recv in v["messages"]}
        for rsu, seq, send_us, _ in in_window:
            region, router = region_of[rsu]
            if not expected(v, region, send_us):
                continue
            due += 1
            if (rsu, seq) in heard:
                delivered += 1
                across += router != plan.router
                latency.append((heard[rsu, seq][1] - send_us) / 1e3)
    used = sorted({r.router for r in rsus} | {v.router for v in vehicles})  # another may be up, idle
    cpu = [(window["end"]["cpu"][i] - window["start"]["cpu"][i]) / wall_s * 100 for i in used]
    uplink = [b - a for a, b in zip(window["start"]["sent"], window["end"]["sent"], strict=True)]
    written = [b - a for a, b in zip(window["start"]["wchar"], window["end"]["wchar"], strict=True)]
    published = [sum(n for rsu, *_, n in in_window if rsu == s["rsu_id"]) for s in sent]
    rejected: dict[str, int] = {}
    for v in got:
        for reason, n in v["rejected"].items():
            rejected[reason] = rejected.get(reason, 0) + n
    return {
        "routers": len(cpu),
        "rsus": len(rsus),
        "vehicles": len(vehicles),
        "window_s": round(wall_s, 3),
        "published": len(in_window),
        "due": due,
        "delivered": delivered,
        "delivered_per_s": round(delivered / wall_s, 2),
        "delivered_across_mesh": across,
        "latency_ms": {"p50": pct(latency, 50), "p99": pct(latency, 99)},
        "loss": round(1 - delivered / due, 5) if due else None,
        "router_cpu_pct": [round(c, 1) for c in cpu],
        "rsu_uplink_bytes": uplink,
        "rsu_uplink_bytes_per_s": [round(u / wall_s) for u in uplink],
        "rsu_published_bytes": published,  # the messages themselves: uplink minus them is Zenoh's framing
        "rsu_wchar_bytes": written,  # write(2) and the like only: Zenoh's sendmsg is not in it
        "rejected": rejected,
        "overwritten": sum(v["overwritten"] for v in got),
        "skipped_late": sum(s["skipped_late"] for s in sent),
        "decode_ms_p50": pct([v["decode_ms"]["p50"] for v in got if v["decoded"]], 50),
    }


def pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if values else None
