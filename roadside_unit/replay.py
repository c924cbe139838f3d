"""A replaying RSU: publishes a recorded stream (roadside_unit/record.py) at the RSU's rate, as
the real RSU would, without torch or the network.

Everything a vehicle checks is real: each message gets a fresh seq (+1 per message from 0), fresh
capture and send times and a new signature by this RSU's key; its signed meta is answered on its
queryable and its liveliness token is held while it runs. Only the tensors are the recording's
(the codec ran once, when it was recorded). It counts what it published (messages, bytes, how
late each left); benchmarks/bench_scale.py reads its uplink from the kernel (its TCP sockets'
bytes sent), which would grow with the vehicles if the fan-out happened here, not at the router.

    python -m roadside_unit.replay --recording FILE --key KEY --connect tcp/127.0.0.1:7447 \
        [--region demo] [--rsu-id ID] [--rate-hz R] [--duration-s S] [--stats OUT.json]
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from shared.data.replay import now_us
from shared.io import fail, write_json_atomic
from shared.metrics.report import percentiles
from shared.transport.bridge import declare_alive, serve_queryable
from shared.transport.keys import alive_key, bev_key, check_chunk, meta_key
from shared.transport.session import block_qos, deploy_config, open_session
from shared.wire import encode_message
from shared.wire.recording import Recording, read_recording
from shared.wire.signing import Signer, load_signer


class ReplayRsu:
    """One RSU of ``region`` named ``rsu_id``, publishing ``recording`` at ``rate_hz``."""

    def __init__(
        self, recording: Recording, signer: Signer, region: str, rsu_id: str, rate_hz: float
    ) -> None:
        self.recording, self.signer = recording, signer
        self.region, self.rsu_id, self.rate_hz = region, rsu_id, rate_hz
        self.stop = threading.Event()
        self.sent: list[tuple[int, int, int]] = []  # (seq, send time, bytes) per published message
        self.nbytes = 0
        self.late_ms: list[float] = []  # how long after its due time each message left
        self.sign_ms: list[float] = []  # restamping, encoding and signing one message
        self.skipped = 0  # frames more than a period late: gone, as a camera's would be

    def meta(self) -> bytes:
        """The recorded meta, naming this RSU, its region and rate, signed by its key."""
        update = {"rsu_id": self.rsu_id, "region": self.region, "rate_hz": round(self.rate_hz, 3)}
        return encode_message("meta", self.recording.meta.model_copy(update=update), signer=self.signer)

    def message(self, seq: int) -> tuple[bytes, int]:
        """Frame ``seq`` (the recording's frames in a loop), captured and sent now, signed; and
        its send time (stamped before signing, as the real RSU's ``Rsu.message`` does)."""
        start = time.perf_counter()
        frame = self.recording.frames[seq % len(self.recording.frames)]
        stamp = now_us()
        update = {"rsu_id": self.rsu_id, "seq": seq, "capture_ts_us": stamp, "send_ts_us": stamp}
        header = frame.header.model_copy(update=update)
        data = encode_message("bev", header, frame.payload, signer=self.signer)
        self.sign_ms.append((time.perf_counter() - start) * 1e3)
        return data, stamp

    def publish(self, put: Callable[[bytes], object], start_us: int, duration_s: float | None) -> None:
        """Frame k is due at ``start_us`` + k periods, until ``duration_s`` or ``stop``; a start
        already past begins at the next period (a late start is not a late frame)."""
        period_s, seq = 1.0 / self.rate_hz, 0
        k = max(0, math.ceil((time.time() - start_us / 1e6) / period_s))
        while not self.stop.is_set() and (duration_s is None or k * period_s < duration_s):
            due_s = start_us / 1e6 + k * period_s
            if self.stop.wait(max(0.0, due_s - time.time())):
                break
            k += 1
            late_s = time.time() - due_s
            if late_s > period_s:  # the next frame is already due: this one is gone
                self.skipped += 1
                continue
            data, sent_us = self.message(seq)
            put(data)
            self.sent.append((seq, sent_us, len(data)))
            self.late_ms.append(late_s * 1e3)
            self.nbytes += len(data)
            seq += 1

    def run(self, connect: list[str], start_us: int, duration_s: float | None, stay: bool) -> None:
        session = open_session(deploy_config("rsu"), connect=connect)
        try:
            pub = session.declare_publisher(bev_key(self.region, self.rsu_id), **block_qos())
            meta = self.meta()  # served as is to every query
            queryable = serve_queryable(session, meta_key(self.region, self.rsu_id), lambda _params: meta)
            token = declare_alive(session, alive_key(self.region, self.rsu_id))
            print("ready", flush=True)
            self.publish(pub.put, start_us, duration_s)
            if stay:  # its counters stay readable until the caller is done with them
                self.stop.wait()
            time.sleep(0.2)  # the last messages leave before the session goes
            token.undeclare()
            queryable.undeclare()
            pub.undeclare()
        finally:
            session.close()

    def stats(self) -> dict:
        return {
            "rsu_id": self.rsu_id,
            "region": self.region,
            "rate_hz": self.rate_hz,
            "published": len(self.sent),
            "published_bytes": self.nbytes,
            "skipped_late": self.skipped,
            "sent": self.sent,
            "late_ms": percentiles(self.late_ms),
            "sign_ms": percentiles(self.sign_ms),
        }


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m roadside_unit.replay", description=__doc__.splitlines()[0])
    p.add_argument("--recording", type=Path, required=True, help="a file of roadside_unit.record")
    p.add_argument("--key", type=Path, required=True, help="PEM private key that signs every message")
    p.add_argument("--connect", nargs="+", required=True, help="router endpoints, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--region", default="demo")
    p.add_argument("--rsu-id", help="default: the recorded RSU's")
    p.add_argument("--rate-hz", type=float, help="default: the recorded RSU's rate (its meta's)")
    p.add_argument("--start-wall-us", type=int, help="when frame 0 is due (default: now)")
    p.add_argument("--duration-s", type=float, help="publish this long (default: until SIGTERM)")
    p.add_argument("--stay", action="store_true", help="after --duration-s, stay up until SIGTERM")
    p.add_argument("--stats", type=Path, help="write the counts here at exit")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    try:
        recording = read_recording(args.recording)
        signer = load_signer(args.key)
        rsu_id = check_chunk(args.rsu_id or recording.meta.rsu_id, "--rsu-id")
        region = check_chunk(args.region, "--region")
    except ValueError as exc:
        return fail(str(exc))
    rate_hz = args.rate_hz if args.rate_hz is not None else recording.meta.rate_hz
    if not 0 < rate_hz <= 1000:
        return fail(f"--rate-hz must be in (0, 1000], got {rate_hz}")
    if args.duration_s is not None and args.duration_s <= 0:
        return fail(f"--duration-s must be > 0, got {args.duration_s}")
    rsu = ReplayRsu(recording, signer, region, rsu_id, rate_hz)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: rsu.stop.set())
    try:
        rsu.run(args.connect, args.start_wall_us or now_us(), args.duration_s, args.stay)
    except ValueError as exc:  # TransportConfigError: no router there, a bad endpoint
        return fail(str(exc))
    if args.stats is not None:
        write_json_atomic(args.stats, rsu.stats(), indent=2)
    print(f"{rsu_id}: {len(rsu.sent)} messages published ({rsu.nbytes} bytes)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
