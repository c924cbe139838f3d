"""Transport over real Zenoh processes on loopback: a router child, publisher children, and
this process as the vehicle. Children are started with subprocess (never forked after a
session is open) and always reaped in ``finally`` blocks."""

from __future__ import annotations

import asyncio
import os
import queue
import random
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from shared.transport import (
    LatestSlot,
    LivelinessWatcher,
    Received,
    alive_key,
    bev_key,
    deploy_config,
    heartbeat_key,
    meta_key,
    open_session,
    query_once,
    region_wildcard,
    rsu_of_key,
    subscribe_latest,
)
from shared.transport.link_arrival import ArrivalHold

REPO = Path(__file__).resolve().parents[1]

ROUTER = """
import sys
from shared.transport.session import deploy_config, open_session
with open_session(deploy_config("router"), listen=[sys.argv[1]]):
    print("READY", flush=True)
    sys.stdin.read()
"""

# argv: endpoint key count size interval_s alive_key|-
PUBLISHER = """
import random, sys, time
import zenoh
from shared.transport.bridge import declare_alive
from shared.transport.session import deploy_config, open_session
endpoint, key, count, size, interval, alive = sys.argv[1:7]
count, size, interval = int(count), int(size), float(interval)
with open_session(deploy_config("rsu"), connect=[endpoint]) as session:
    token = declare_alive(session, alive) if alive != "-" else None
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    print("READY", flush=True)
    if count:
        deadline = time.monotonic() + 5.0
        while not pub.matching_status and time.monotonic() < deadline:
            time.sleep(0.01)
        for i in range(count):
            payload = random.Random(i).randbytes(size)
            pub.put(payload, attachment=f"{i} {time.time_ns() // 1000}".encode())
            if interval:
                time.sleep(interval)
        print("DONE", flush=True)
    sys.stdin.read()
"""

# argv: endpoint key count latency_ms: publishes through an emulated link, as an RSU does
LINKED_PUBLISHER = """
import asyncio, sys, time
import zenoh
from shared.transport.link import LinkProfile, LinkSender
from shared.transport.session import deploy_config, open_session
endpoint, key, count, latency = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
async def main(pub):
    sender = LinkSender.for_profile(LinkProfile(name="slow", bandwidth_mbps=8.0, latency_ms=latency))
    for i in range(count):
        await sender.send(bytes([i]) * 10_000, lambda b, stamp: pub.put(b, attachment=stamp))
        await asyncio.sleep(0.05)
    await sender.drain()
with open_session(deploy_config("rsu"), connect=[endpoint]) as session:
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    print("READY", flush=True)
    deadline = time.monotonic() + 5.0
    while not pub.matching_status and time.monotonic() < deadline:
        time.sleep(0.01)
    asyncio.run(main(pub))
    print("DONE", flush=True)
    sys.stdin.read()
"""

# argv: endpoint key
QUERYABLE = """
import sys
from shared.transport.bridge import serve_queryable
from shared.transport.session import deploy_config, open_session
endpoint, key = sys.argv[1:3]
def reply(params: str) -> bytes:
    if params == "fail=1":
        raise RuntimeError("asked to fail")
    return b"meta:" + params.encode()
with open_session(deploy_config("rsu"), connect=[endpoint]) as session:
    queryable = serve_queryable(session, key, reply)
    print("READY", flush=True)
    sys.stdin.read()
"""


class Child:
    """A python -c child whose stdout lines are read by a thread (so waits can time out)."""

    def __init__(self, code: str, *args: str) -> None:
        env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, *args],
            cwd=REPO,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.output: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.output.append(line)
            self.lines.put(line.strip())

    def wait_for(self, word: str, timeout_s: float = 8.0) -> None:
        deadline = time.monotonic() + timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                if self.lines.get(timeout=remaining) == word:
                    return
            except queue.Empty:
                break
        raise AssertionError(f"child never printed {word!r}; output:\n{''.join(self.output)}")

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(5)

    def stop(self) -> None:
        """Ask the child to exit (close its stdin), kill it if it does not within 3 s."""
        if self.proc.poll() is None:
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.close()
                self.proc.wait(3)
            except (subprocess.TimeoutExpired, BrokenPipeError):
                self.kill()
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            self.proc.stdin.close()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    child = Child(ROUTER, endpoint)
    try:
        child.wait_for("READY")
        yield endpoint
    finally:
        child.stop()


@pytest.fixture()
def vehicle(router: str) -> Iterator[zenoh.Session]:
    session = open_session(deploy_config("vehicle"), connect=[router])
    try:
        yield session
    finally:
        session.close()


def seq_and_send_us(attachment: bytes | None) -> tuple[int, int]:
    assert attachment is not None
    seq, send_us = attachment.split()
    return int(seq), int(send_us)


def test_large_payloads_arrive_intact_with_block(router: str, vehicle: zenoh.Session) -> None:
    key, count, size = bev_key("r1", "rsu-a"), 20, 300_000
    got: list[tuple[bytes, bytes]] = []
    sub = vehicle.declare_subscriber(
        key, lambda s: got.append((s.payload.to_bytes(), s.attachment.to_bytes()))
    )
    pub = Child(PUBLISHER, router, key, str(count), str(size), "0", "-")
    try:
        pub.wait_for("DONE")
        deadline = time.monotonic() + 5.0
        while len(got) < count and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        pub.stop()
        sub.undeclare()
    assert len(got) == count  # BLOCK: nothing dropped even back to back
    for i, (payload, attachment) in enumerate(got):
        assert seq_and_send_us(attachment)[0] == i
        assert payload == random.Random(i).randbytes(size)


def test_one_way_latency_100kb_via_router(router: str, vehicle: zenoh.Session) -> None:
    key, count = bev_key("r1", "rsu-lat"), 100
    delays_ms: list[float] = []

    def on_sample(sample: zenoh.Sample) -> None:
        recv_us = time.time_ns() // 1000
        delays_ms.append((recv_us - seq_and_send_us(sample.attachment.to_bytes())[1]) / 1e3)

    sub = vehicle.declare_subscriber(key, on_sample)
    pub = Child(PUBLISHER, router, key, str(count), "100000", "0.01", "-")
    try:
        pub.wait_for("DONE")
        deadline = time.monotonic() + 3.0
        while len(delays_ms) < count and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        pub.stop()
        sub.undeclare()
    assert len(delays_ms) == count
    p50 = statistics.median(delays_ms)
    p99 = sorted(delays_ms)[int(0.99 * (count - 1))]
    print(f"\none-way latency 100 KB via router (loopback, shm off): p50 {p50:.2f} ms, p99 {p99:.2f} ms")
    assert 0 <= p50 < 50  # generous: the machine may be busy


def test_latest_slot_keeps_only_newest_for_slow_consumer(router: str, vehicle: zenoh.Session) -> None:
    key, count = bev_key("r1", "rsu-b"), 40

    async def consume() -> tuple[list[int], LatestSlot[Received], list[Received]]:
        loop = asyncio.get_running_loop()
        slot: LatestSlot[Received] = LatestSlot()
        sub = subscribe_latest(
            vehicle, region_wildcard("r1", "bev"), loop, slot, lambda r: rsu_of_key(r.key)[1]
        )
        pub = Child(PUBLISHER, router, key, str(count), "10000", "0.005", "-")
        seqs: list[int] = []
        items: list[Received] = []
        try:
            pub.wait_for("READY")
            while not seqs or seqs[-1] < count - 1:
                item = await asyncio.wait_for(slot.get(), 8.0)
                items.append(item)
                seqs.append(seq_and_send_us(item.attachment)[0])
                await asyncio.sleep(0.05)  # a slow consumer: ~10 frames arrive meanwhile
        finally:
            pub.stop()
            sub.undeclare()
        return seqs, slot, items

    seqs, slot, items = asyncio.run(consume())
    assert seqs == sorted(set(seqs)) and seqs[-1] == count - 1
    assert len(seqs) < count / 2
    assert slot.put_count == count
    assert slot.dropped_stale == count - len(seqs)
    assert slot.pending() == 0 and slot.rejected == 0
    for seq, item in zip(seqs, items, strict=True):
        assert item.key == key and item.payload == random.Random(seq).randbytes(10_000)
    assert all(it.recv_us >= seq_and_send_us(it.attachment)[1] for it in items)


def test_emulated_link_is_held_to_its_stamped_arrival(router: str, vehicle: zenoh.Session) -> None:
    """An RSU-side LinkSender process -> router -> this vehicle through an ArrivalHold: each
    sample reaches the slot at the radio model's delivery time, not when Zenoh delivered it."""
    key, count, latency_ms = bev_key("r1", "rsu-l"), 5, 80.0

    async def consume() -> list[Received]:
        loop = asyncio.get_running_loop()
        slot: LatestSlot[Received] = LatestSlot()
        hold = ArrivalHold()
        sub = subscribe_latest(vehicle, key, loop, slot, hold=hold)
        pub = Child(LINKED_PUBLISHER, router, key, str(count), str(latency_ms))
        items: list[Received] = []
        try:
            pub.wait_for("READY")
            while len(items) < count:
                items.append(await asyncio.wait_for(slot.get(), 8.0))
        finally:
            pub.stop()
            sub.undeclare()
            hold.close()
        return items

    items = asyncio.run(consume())
    assert [it.payload[0] for it in items] == list(range(count))
    for it in items:
        assert it.stamp is not None
        # 10 kB at 8 Mbit/s leaves the radio 10 ms after the hand-over and arrives 80 ms later;
        # the departure stamp is the actual publish, which may run late, never early
        in_air_us = it.stamp.arrival_us - it.stamp.departure_us
        assert latency_ms * 1e3 - 20_000 < in_air_us <= latency_ms * 1e3 + 500
        assert it.recv_us >= it.stamp.arrival_us  # never handed on early
        assert it.zenoh_us - it.stamp.departure_us < latency_ms * 1e3  # the real hop was shorter
        assert it.hold_us > 0


def test_latest_slot_threads_keys_and_wakeups() -> None:
    async def main() -> None:
        slot: LatestSlot[int] = LatestSlot()
        slot.put_threadsafe(1, "a")
        slot.put_threadsafe(2, "a")  # overwrites the unread 1
        slot.put_threadsafe(10, "b")
        assert slot.dropped_stale == 1 and slot.pending() == 2
        assert await slot.get() == 2  # oldest update first: "a" then "b"
        assert slot.take_latest("b") == 10 and slot.take_latest("b") is None
        waiter = asyncio.ensure_future(slot.get("c"))
        await asyncio.sleep(0.01)
        worker = threading.Thread(
            target=lambda: [slot.put_threadsafe(i, k) for i in range(100) for k in "cd"]
        )
        worker.start()
        assert await asyncio.wait_for(waiter, 2.0) in range(100)
        worker.join()
        await asyncio.sleep(0.01)
        rest = slot.take_all()
        assert rest["d"] == 99 and rest.get("c", 99) == 99
        assert slot.put_count == 203 and slot.pending() == 0

    asyncio.run(main())


def test_liveliness_follows_publisher_process(router: str, vehicle: zenoh.Session) -> None:
    token_key = alive_key("r1", "rsu-c")

    async def watch() -> tuple[bool, float, set[tuple[str, str]]]:
        loop = asyncio.get_running_loop()
        pub = Child(PUBLISHER, router, heartbeat_key("r1", "rsu-c"), "0", "0", "0", token_key)
        watcher = None
        try:
            pub.wait_for("READY")
            # Declared after the token exists: history=True must report it.
            watcher = LivelinessWatcher(vehicle, region_wildcard("r1", "alive"), loop)
            appeared = await watcher.wait_until(lambda alive: token_key in alive, 5.0)
            rsus = watcher.alive_rsus()
            pub.proc.send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
            gone = await watcher.wait_until(lambda alive: token_key not in alive, 5.0)
            assert gone, "token still alive 5 s after SIGKILL"
            return appeared, time.monotonic() - t_kill, rsus
        finally:
            pub.stop()
            if watcher is not None:
                watcher.close()

    appeared, gone_after_s, rsus = asyncio.run(watch())
    print(f"\nliveliness token gone {gone_after_s * 1e3:.0f} ms after SIGKILL")
    assert appeared
    assert rsus == {("r1", "rsu-c")}
    assert gone_after_s < 5.0


def test_queryable_round_trip(router: str, vehicle: zenoh.Session) -> None:
    key = meta_key("r1", "rsu-d")

    async def ask() -> tuple[bytes | None, bytes | None, bytes | None]:
        child = Child(QUERYABLE, router, key)
        try:
            child.wait_for("READY")
            reply, deadline = None, time.monotonic() + 5.0
            while reply is None and time.monotonic() < deadline:  # declaration may still travel
                reply = await query_once(vehicle, f"{key}?grid=1", 1.0)
            failed = await query_once(vehicle, f"{key}?fail=1", 2.0)
            nobody = await query_once(vehicle, meta_key("r1", "nobody"), 0.5)
            return reply, failed, nobody
        finally:
            child.stop()

    reply, failed, nobody = asyncio.run(ask())
    assert reply == b"meta:grid=1"
    assert failed is None  # an error reply is not a payload
    assert nobody is None
