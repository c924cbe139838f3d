"""A listening vehicle: receives its region's RSU messages, checks and decodes every one, runs no
network. What a crowd of vehicles costs the router and the RSUs is then measurable on a small
machine (benchmarks/bench_scale.py), with the vehicle's real receiving path:

* a Zenoh session on the router, subscribed to ``v2i/<region>/*/bev``;
* the real gate in the Zenoh callback (vehicle_client/gate.py: signature against the trust
  store, time window, verified meta naming the model, replay cache), fed by the real meta book
  (vehicle_client/rsu_meta.py) from the RSUs' liveliness tokens;
* the real decode of each accepted message (vehicle_client/rsu_feed.py ``RsuFeed.decode``).

The model id and grid a vehicle's checkpoint would give are read from the recording's meta
instead, which keeps torch out of the process. With several ``--region`` options it crosses from
one to the next on SIGUSR1: it subscribes to the next region, and leaves the current one
``OVERLAP_S`` later (make before break, as a vehicle that sees the border coming). Its JSON
lists each decoded message: region, RSU, seq, send time and receive time.

    python -m vehicle_client.listener --recording FILE --trust-store STORE --connect EP \
        --region A [--region B] [--wait-rsus N] --out OUT.json
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys
from pathlib import Path

import uvloop
import zenoh

from shared.data.replay import cancel_on_sigterm, now_us
from shared.io import fail, write_json_atomic
from shared.metrics.report import percentiles
from shared.transport.bridge import LatestSlot, LivelinessWatcher, Received, subscribe_latest
from shared.transport.keys import check_chunk, region_wildcard, rsu_of_key
from shared.transport.session import deploy_config, open_session
from shared.wire.recording import Recording, read_recording
from shared.wire.trust import Acceptance, TrustStore, load_trust_store
from vehicle_client.gate import Gate
from vehicle_client.rsu_feed import RsuFeed
from vehicle_client.rsu_meta import MetaBook

OVERLAP_S = 0.5  # both regions subscribed while crossing: the new one's declaration has to travel
WAIT_RSUS_S = 30.0  # how long --wait-rsus waits for the RSUs' metas before giving up


class RegionWatch:
    """One region as the vehicle sees it: its RSUs' tokens and verified metas, and a gate."""

    def __init__(
        self, session: zenoh.Session, region: str, store: TrustStore, recording: Recording, window_ms: tuple
    ) -> None:
        """``window_ms``: the gate's (future_ms, max_age_ms)."""
        self.session, self.region = session, region
        acceptance = Acceptance(store, region)
        self.book = MetaBook(session, region, acceptance, recording.meta.model_id, recording.meta.grid)
        self.gate = Gate(acceptance, self.book.state, *window_ms)
        self.alive = LivelinessWatcher(session, region_wildcard(region, "alive"), asyncio.get_running_loop())
        self.following = asyncio.create_task(self.book.follow(self.alive))
        self.subscriber: zenoh.Subscriber | None = None

    def verified(self) -> int:
        """How many live RSUs of the region may be fused (their signed meta verified)."""
        return len(self.book.fusable(self.book.live(self.alive)))

    def subscribe(self, slot: LatestSlot[Received]) -> None:
        key, loop = region_wildcard(self.region, "bev"), asyncio.get_running_loop()
        rsu = lambda item: rsu_of_key(item.key)[1]  # noqa: E731  (one slot entry per RSU)
        check = self.gate.check("bev")
        self.subscriber = subscribe_latest(self.session, key, loop, slot, key_fn=rsu, check=check)

    def unsubscribe(self) -> None:
        if self.subscriber is not None:
            self.subscriber.undeclare()
            self.subscriber = None

    def close(self) -> None:
        self.following.cancel()
        self.unsubscribe()
        self.alive.close()


class Listener:
    """One vehicle: its regions in order, every message it decoded, the times it subscribed."""

    def __init__(self, recording: Recording, store: TrustStore, args: argparse.Namespace) -> None:
        self.recording, self.store, self.args = recording, store, args
        self.slot: LatestSlot[Received] = LatestSlot()
        self.feed = RsuFeed(self.slot, recording.shape, recording.meta.grid)
        self.messages: list[tuple[str, str, int, int, int]] = []  # region, rsu, seq, send_us, recv_us
        self.decode_ms: list[float] = []
        self.subscribed: list[list] = []  # [region, from_us, until_us or None]
        self.watches: list[RegionWatch] = []
        self.crossing = asyncio.Event()
        self.verified = 0

    async def run(self) -> None:
        args = self.args
        session = open_session(args.zenoh_config or deploy_config("vehicle"), connect=args.connect)
        try:
            window = (args.future_ms, args.max_age_ms)
            self.watches = [RegionWatch(session, r, self.store, self.recording, window) for r in args.region]
            await self.wait_verified(args.wait_rsus)
            self.enter(0)
            asyncio.get_running_loop().add_signal_handler(signal.SIGUSR1, self.crossing.set)
            print("ready", flush=True)
            crossing = asyncio.create_task(self.cross())
            try:
                while True:
                    self.ingest(await self.slot.get())
            finally:
                crossing.cancel()
        finally:
            self.verified = sum(len(w.book.ever_verified) for w in self.watches)
            for watch in self.watches:
                watch.close()
            session.close()

    async def wait_verified(self, n: int) -> None:
        loop = asyncio.get_running_loop()
        end = loop.time() + WAIT_RSUS_S
        while sum(w.verified() for w in self.watches) < n:
            if loop.time() > end:
                raise ValueError(f"--wait-rsus {n}: only {sum(w.verified() for w in self.watches)} verified")
            await asyncio.sleep(0.05)

    def enter(self, i: int) -> None:
        self.watches[i].subscribe(self.slot)
        self.subscribed.append([self.watches[i].region, now_us(), None])

    async def cross(self) -> None:
        """On each SIGUSR1: into the next region, out of the current one OVERLAP_S later."""
        for i in range(1, len(self.watches)):
            await self.crossing.wait()
            self.crossing.clear()
            self.enter(i)
            await asyncio.sleep(OVERLAP_S)
            self.watches[i - 1].unsubscribe()
            self.subscribed[i - 1][2] = now_us()

    def ingest(self, item: Received) -> None:
        frame = self.feed.decode(item)  # the gate has passed it: this is the vehicle's decode
        if frame is None:
            return
        region = rsu_of_key(item.key)[0]
        header = frame.header
        self.messages.append((region, header.rsu_id, header.seq, header.send_ts_us, frame.recv_us))
        self.decode_ms.append(frame.decode_ms)

    def report(self) -> dict:
        latency = [(recv - send) / 1e3 for *_, send, recv in self.messages]
        return {
            "regions": self.args.region,
            "subscribed": self.subscribed,
            "verified_rsus": self.verified,
            "decoded": len(self.messages),
            "rejected": dict(self.feed.rejected + self.slot.rejected_by),
            "overwritten": self.slot.dropped_stale,  # replaced in the slot before they were decoded
            "latency_ms": percentiles(latency),
            "decode_ms": percentiles(self.decode_ms),
            "messages": self.messages,
        }


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m vehicle_client.listener", description=__doc__.splitlines()[0])
    p.add_argument("--recording", type=Path, required=True, help="the RSUs' recording (its meta: the model)")
    p.add_argument("--trust-store", type=Path, required=True, help="the RSU keys it trusts")
    p.add_argument("--connect", nargs="+", required=True, help="router endpoints, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--zenoh-config", type=Path, help="default deploy/zenoh/vehicle.json5")
    p.add_argument("--region", action="append", required=True, help="its region; more: crossed on SIGUSR1")
    p.add_argument("--wait-rsus", type=int, default=0, help="ready once this many RSUs' metas verified")
    p.add_argument("--future-ms", type=float, default=40.0, help="the gate's window: how far ahead")
    p.add_argument("--max-age-ms", type=float, default=2000.0, help="the gate's window: how old")
    p.add_argument("--out", type=Path, required=True, help="the JSON written at exit (SIGTERM)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    if args.wait_rsus < 0:
        return fail(f"--wait-rsus must be >= 0, got {args.wait_rsus}")
    try:
        for region in args.region:
            check_chunk(region, "--region")
        listener = Listener(read_recording(args.recording), load_trust_store(args.trust_store), args)
    except ValueError as exc:
        return fail(str(exc))
    try:
        uvloop.run(cancel_on_sigterm(listener.run()))
    except asyncio.CancelledError:
        pass  # SIGTERM: how it is stopped
    except ValueError as exc:  # no router there, RSUs never verified
        return fail(str(exc))
    write_json_atomic(args.out, listener.report())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
