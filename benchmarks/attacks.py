"""An attacker on the router: a second Zenoh session that anyone who can reach it could open.

It listens to the real RSU's BEV messages and, from the newest one, puts at ``rate_hz`` on the
real RSU's key each of the attacks below in turn, and as many messages of a made-up RSU (with its
own liveliness token and meta) on that RSU's key. It also answers meta queries for the real RSU
with a meta of its own. benchmarks/bench_trust.py counts what the vehicle made of each.
"""

from __future__ import annotations

import hashlib
import os
import queue
import threading
import time
from collections.abc import Callable

import msgpack

from shared.checkpoint import read_checkpoint, rsu_half_id
from shared.geometry import Pose
from shared.transport import alive_key, bev_key, meta_key
from shared.transport.bridge import declare_alive, serve_queryable
from shared.transport.session import deploy_config, open_session
from shared.wire import (
    DEFAULT_CODEC,
    GridSpec,
    MetaHeader,
    PoseSpec,
    WireError,
    decode_message,
    encode_message,
)
from shared.wire.signing import Signer, generate_key

FAKE = "rsu-fake"  # the made-up RSU
HOUR_US = 3_600_000_000


def later(real: bytes, by: int, **update: object) -> tuple[MetaHeader, bytes]:
    msg = decode_message(real)
    return msg.header.model_copy(update={"seq": msg.header.seq + by, **update}), msg.payload


def broken_signature(real: bytes) -> bytes:
    """The real signature over a header whose seq was changed."""
    env = msgpack.unpackb(real, raw=False)
    header = msgpack.unpackb(env["header"], raw=False)
    env["header"] = msgpack.packb({**header, "seq": header["seq"] + 2000})
    return msgpack.packb(env, use_bin_type=True)


def decodes(data: bytes) -> bool:
    try:
        decode_message(data)
    except WireError:
        return False
    return True


def attacks(attacker: Signer) -> dict[str, Callable[[bytes], bytes]]:
    """What the attacker puts on the real RSU's key, by name, each made from a real message."""
    return {
        "random bytes": lambda real: os.urandom(len(real)),
        "unsigned copy, later seq": lambda real: encode_message("bev", *later(real, 1000)),
        "signed by the attacker's key": lambda real: encode_message(
            "bev", *later(real, 1000), signer=attacker
        ),
        "real signature, changed header": broken_signature,
        "dated an hour ahead": lambda real: encode_message(
            "bev", *later(real, 3000, capture_ts_us=decode_message(real).header.capture_ts_us + HOUR_US)
        ),
        "the real message again (replay)": lambda real: real,
    }


def fake_meta(rsu_id: str, attacker: Signer, checkpoint: str) -> bytes:
    """A meta for ``rsu_id`` signed by the attacker, naming the model the vehicle runs."""
    ckpt = read_checkpoint(checkpoint)
    header = MetaHeader(
        rsu_id=rsu_id,
        region="demo",
        grid=GridSpec.of(ckpt.network.rsu_bev.to_grid()),
        world_from_grid=PoseSpec.of(Pose.identity()),
        cameras=[],
        model_id=rsu_half_id(ckpt),
        codec=DEFAULT_CODEC,
        rate_hz=10.0,
    )
    return encode_message("meta", header, signer=attacker)


class Attacker:
    """Run it with ``with Attacker(endpoint, real_rsu, checkpoint, rate_hz):`` around the drive;
    ``sent`` counts its puts by attack. ``target``: the region it puts in (and declares its
    made-up RSU in); another region than the vehicle's makes the same traffic and work on this
    machine (the attacker's, the router's) reach no vehicle: the control of a flood benchmark."""

    def __init__(
        self, endpoint: str, real_rsu: str, checkpoint: str, rate_hz: float, target: str = "demo"
    ) -> None:
        self.endpoint, self.real_rsu, self.checkpoint, self.rate_hz = endpoint, real_rsu, checkpoint, rate_hz
        self.target = target
        self.signer = Signer(generate_key())
        self.sent: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> Attacker:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self._stop.set()
        self._thread.join(timeout=30)

    def _run(self) -> None:
        heard: queue.Queue[bytes] = queue.Queue()
        deadline = time.time() + 60
        while True:  # the router may still be starting
            try:
                session = open_session(deploy_config("vehicle"), connect=[self.endpoint])
                break
            except ValueError:
                if time.time() > deadline:
                    raise
                time.sleep(0.2)
        with session:
            sub = session.declare_subscriber(
                bev_key("demo", self.real_rsu), lambda s: heard.put(s.payload.to_bytes())
            )
            metas = {r: fake_meta(r, self.signer, self.checkpoint) for r in (FAKE, self.real_rsu)}
            answers = [
                serve_queryable(session, meta_key("demo", r), lambda _p, m=m: m) for r, m in metas.items()
            ]
            token = declare_alive(session, alive_key("demo", FAKE))
            self._flood(session, heard)
            token.undeclare()
            for answer in answers:
                answer.undeclare()
            sub.undeclare()

    def _flood(self, session: object, heard: queue.Queue[bytes]) -> None:
        kinds, newest, turn = attacks(self.signer), None, 0
        real_key, fake_key = bev_key(self.target, self.real_rsu), bev_key(self.target, FAKE)
        pool: list[tuple[str, bytes]] = []
        ours: set[bytes] = set()
        next_put = time.monotonic()
        while not self._stop.is_set():
            while not heard.empty():  # the newest real message: the attacks are made from it once
                data = heard.get_nowait()
                if hashlib.sha256(data).digest() in ours or not decodes(data):
                    continue  # one of its own, heard back
                newest = data
                pool = [(name, make(newest)) for name, make in kinds.items()]
                header, payload = later(newest, 0, rsu_id=FAKE)
                fake = encode_message("bev", header, payload, signer=self.signer)
                ours = {hashlib.sha256(d).digest() for _, d in pool}
            if newest is None:
                time.sleep(0.01)
                continue
            name, data = pool[turn % len(pool)]
            session.put(real_key, data)  # type: ignore[attr-defined]
            session.put(fake_key, fake)  # type: ignore[attr-defined]
            self.sent[name] = self.sent.get(name, 0) + 1
            self.sent["made-up RSU"] = self.sent.get("made-up RSU", 0) + 1
            turn += 1
            next_put += 1.0 / self.rate_hz
            time.sleep(max(0.0, next_put - time.monotonic()))
