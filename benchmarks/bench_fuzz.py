"""A fuzz run over every decoder of untrusted input: whatever bytes arrive, each accepts them as a
valid message or rejects them with a named reason (docs/PROTOCOL.md 7), and does nothing else.

    python -m benchmarks.bench_fuzz [--inputs 10000] [--seed 0]

Targets: each message type through ``decode_message`` and its payload's decoder (bev, meta,
heartbeat, tile); the bev and tile messages through the vehicle's RsuFeed and TileFeed (the RSU
key, the shape and grid its model takes, feature bounds); signed bev messages through the
vehicle's gate (vehicle_client/gate.py: the acceptance window, the meta, replays, the trust store
and the signature); and ``decode_tensor`` under every codec setting. Each input is a valid
message (or tensor payload) mutated once (benchmarks/fuzz_inputs.py, benchmarks/fuzz_tensors.py);
tests/test_fuzz_*.py draw the same mutations through hypothesis. A crash is any other exception,
an input that takes over a second, or an accepted input that breaks the format's promises (a
header that does not survive re-encoding, a tensor not of its shape or not finite, a tile not of
its grid's size, a message through the gate whose signed bytes are not the RSU's, or one let
through twice); the run records them and exits 1 if there was any.
"""

from __future__ import annotations

import argparse
import functools
import resource
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import lz4.frame
import msgpack
import numpy as np
import pydantic
import zstandard

from benchmarks.common import record
from benchmarks.fuzz_inputs import (
    ARRIVAL_US,
    CAPTURE_US,
    EGO_XY,
    GRID,
    REGION,
    RSU,
    SHAPE,
    TILE_GRID,
    Choices,
    Seeded,
    mutate_message,
    seeds,
    signed_seeds,
    trust_store,
)
from benchmarks.fuzz_tensors import CODECS, TensorCase, mutate_tensor, tensor_seed
from shared.io import one_line
from shared.transport.bridge import LatestSlot, Received
from shared.wire import Decoded, WireError, decode_message, decode_tensor, decode_tile, encode_message
from shared.wire.trust import Acceptance
from vehicle_client.gate import Gate
from vehicle_client.rsu_feed import MAX_FEATURE, RsuFeed
from vehicle_client.rsu_meta import OK
from vehicle_client.tile_feed import TileFeed

REASONS = frozenset({"not_msgpack", "bad_version", "bad_type", "bad_header", "too_large", "bad_payload"})
# what the vehicle's feeds add for a single message (not_newer takes two)
VEHICLE_REASONS = REASONS | {"bad_shape", "bad_values", "bad_key"}
# what the gate adds: its own (vehicle_client/gate.py) and the trust store's (shared/wire/trust.py)
GATE_REASONS = REASONS | {
    *("from_future", "too_old", "no_meta", "wrong_model", "replay", "bad_key"),
    *("unsigned", "unknown_key", "wrong_rsu", "key_not_yet_valid", "key_expired", "region_not_allowed"),
    *("bad_signature",),
}
SLOW_S = 1.0  # an input that takes longer is a crash: a decoder that can be made to spin


class Broken(Exception):
    """A decoder accepted an input and returned something the format promises it never does."""


def promise(ok: bool, what: str) -> None:
    if not ok:
        raise Broken(what)


# ---------------------------------------------------------------------------- oracles


def known(reason: str, reasons: frozenset[str]) -> str:
    promise(reason in reasons, f"unknown rejection reason {reason!r}")
    return reason


def rejection(exc: WireError, reasons: frozenset[str]) -> str:
    """The reason of a WireError, which must be one of ``reasons``, its message one line."""
    promise("\n" not in str(exc), "a rejection message of several lines")
    return known(exc.reason, reasons)


def check_message(msg: Decoded) -> None:
    """What an accepted message promises: re-encoded, it decodes to the same header (every field it
    holds passed the schema), and only bev and tile messages carry a payload."""
    again = decode_message(encode_message(msg.type, msg.header, msg.payload))
    promise(again.header == msg.header, f"a {msg.type} header that does not survive re-encoding")
    promise(msg.type in ("bev", "tile") or msg.payload == b"", f"a {msg.type} message with a payload")


def check_tensor(x: np.ndarray, shape: object) -> None:
    ok = x.dtype == np.float32 and list(x.shape) == list(shape)
    promise(ok, f"a tensor {x.shape} {x.dtype} for {shape}")
    promise(bool(np.isfinite(x).all()), "a tensor with NaN or infinity")


def check_tile(tile: np.ndarray, shape: tuple[int, int]) -> None:
    promise(tile.dtype == np.uint8 and tile.shape == shape, f"a tile {tile.shape} {tile.dtype} for {shape}")


def receive(data: bytes) -> str:
    """What a receiver following docs/PROTOCOL.md 9 makes of ``data``: "accepted" or the reason."""
    out = None
    try:
        msg = decode_message(data)
        if msg.type == "bev":
            out = decode_tensor(msg.payload, msg.header.codec, msg.header.shape)
        elif msg.type == "tile":
            out = decode_tile(msg.payload, msg.header.grid.to_grid().shape)
    except WireError as exc:
        return rejection(exc, REASONS)
    check_message(msg)
    if msg.type == "bev":
        check_tensor(out, msg.header.shape)
    elif msg.type == "tile":
        check_tile(out, msg.header.grid.to_grid().shape)
    return "accepted"


def vehicle(kind: str, data: bytes) -> str:
    """What the vehicle's feed makes of ``data`` arriving on the RSU's ``kind`` key (past the gate,
    vehicle_client/gate.py, whose own first check is the feed's ``decoded_from_rsu``): it counts
    exactly one reason or keeps the message; a kept BEV frame is then looked up for the ego."""
    item = Received(key=f"v2i/{REGION}/{RSU}/{kind}", payload=data, attachment=None, recv_us=CAPTURE_US)
    feed = RsuFeed(LatestSlot(), SHAPE, GRID) if kind == "bev" else TileFeed(LatestSlot(), TILE_GRID, 10.0)
    feed.ingest(item)
    if feed.rejected:
        promise(sum(feed.rejected.values()) == 1, f"one message counted as {dict(feed.rejected)}")
        return known(next(iter(feed.rejected)), VEHICLE_REASONS)
    if isinstance(feed, RsuFeed):
        (frame,) = feed.history[RSU]
        check_tensor(frame.tensor, SHAPE)
        promise(float(np.abs(frame.tensor).max()) <= MAX_FEATURE, "a feature past MAX_FEATURE kept")
        feed.best(CAPTURE_US, 1e3, None, EGO_XY)  # where its grid sits decides whether it is fused
    else:
        check_tile(feed.held[RSU].tile.numpy(), TILE_GRID.to_grid().shape)
    return "accepted"


def decode_case(case: TensorCase) -> str:
    try:
        x = decode_tensor(case.payload, case.codec, case.shape)
    except WireError as exc:
        return rejection(exc, frozenset({"bad_payload"}))
    check_tensor(x, case.shape)
    return "accepted"


def gate(data: bytes) -> str:
    """What a fresh gate of the vehicle (vehicle_client/gate.py) makes of ``data`` arriving on the
    RSU's bev key at ARRIVAL_US, the RSU's meta verified and its key trusted: "accepted" only when
    what ``data`` signs is what the RSU signed (the signature covers everything else), and then
    the same again is a replay; otherwise one known reason."""
    door = Gate(Acceptance(trust_store(), REGION), {RSU: OK}.get)
    item = Received(key=f"v2i/{REGION}/{RSU}/bev", payload=data, attachment=None, recv_us=ARRIVAL_US)
    why = door.reason(item, "bev")
    if why is not None:
        return known(why, GATE_REASONS)
    signed = decode_message(data).signed()
    promise(signed in {decode_message(seed).signed() for seed in signed_seeds()}, "a changed message let in")
    promise(door.reason(item, "bev") == "replay", "a message let in twice")
    return "accepted"


# ---------------------------------------------------------------------------- the run


@dataclass(frozen=True)
class Target:
    make: Callable[[Choices], object]  # one input, from the choices
    judge: Callable[[object], str]  # "accepted" or the rejection reason; raises on a crash


def targets() -> dict[str, Target]:
    def message(kind: str) -> Callable[[Choices], bytes]:
        return lambda c: mutate_message(c, c.pick(seeds()[kind]))

    out = {kind: Target(message(kind), receive) for kind in seeds()}
    for kind in ("bev", "tile"):
        out[f"vehicle {kind}"] = Target(message(kind), functools.partial(vehicle, kind))
    out["vehicle gate"] = Target(lambda c: mutate_message(c, c.pick(signed_seeds())), gate)
    for name in CODECS:
        out[f"tensor {name}"] = Target(lambda c, n=name: mutate_tensor(c, tensor_seed(n)), decode_case)
    return out


def preview(case: object) -> str:
    data = case.payload if isinstance(case, TensorCase) else case
    return data[:48].hex()


def fuzz(target: Target, inputs: int, seed: str) -> dict:
    """``inputs`` mutated inputs judged one by one: accepted, rejected by reason, and crashes."""
    choices, outcomes, crashes, slowest = Seeded(seed), Counter(), [], 0.0
    start = time.perf_counter()
    for i in range(inputs):
        case = target.make(choices)
        began = time.perf_counter()
        try:
            outcome = target.judge(case)
            if time.perf_counter() - began > SLOW_S:
                raise Broken(f"took {time.perf_counter() - began:.1f} s")
        except Exception as exc:  # anything but a named rejection is what this run counts
            outcome = "crash"
            crashes.append({"input": i, "error": one_line(repr(exc)), "starts": preview(case)})
        outcomes[outcome] += 1
        slowest = max(slowest, time.perf_counter() - began)
    return {
        "inputs": inputs,
        "accepted": outcomes.pop("accepted", 0),
        "crashes": outcomes.pop("crash", 0),
        "rejected": dict(sorted(outcomes.items())),
        "seconds": round(time.perf_counter() - start, 2),
        "slowest_ms": round(slowest * 1e3, 2),
        "crash_examples": crashes[:5],
    }


def versions() -> dict[str, str]:
    """The libraries whose parsers the decoders rest on."""
    return {
        "msgpack": ".".join(map(str, msgpack.version)),
        "pydantic": pydantic.VERSION,
        "zstandard": zstandard.__version__,
        "lz4": lz4.__version__,
        "opencv": cv2.__version__,
    }


def peak_rss_mib() -> int:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--inputs", type=int, default=10_000, help="inputs per target")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--record", default="fuzz", help="results/<name>.json to write")
    args = parser.parse_args()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # a line per corrupt PNG
    before_mib = peak_rss_mib()  # what the imports hold (torch, OpenCV), before any input
    rows = {}
    for name, target in targets().items():
        rows[name] = row = fuzz(target, args.inputs, f"{args.seed}:{name}")
        rejected = ", ".join(f"{reason} {n}" for reason, n in row["rejected"].items())
        print(
            f"{name:<26} {row['inputs']} inputs  accepted {row['accepted']}  crashes {row['crashes']}"
            f"  {row['seconds']:.1f} s (slowest {row['slowest_ms']:.1f} ms)  rejected: {rejected}"
        )
    crashes = sum(row["crashes"] for row in rows.values())
    total = {
        "inputs": sum(row["inputs"] for row in rows.values()),
        "crashes": crashes,
        "seconds": round(sum(row["seconds"] for row in rows.values()), 1),
        "peak_rss_mib": peak_rss_mib(),
        "peak_rss_before_mib": before_mib,
    }
    print(f"total: {total['inputs']} inputs, {crashes} crashes, {total['seconds']} s")
    path = record(
        args.record,
        {
            "seed": args.seed,
            "inputs_per_target": args.inputs,
            "slow_s": SLOW_S,
            "libraries": versions(),
            "targets": rows,
            "total": total,
        },
    )
    print(f"recorded {path}")
    if crashes:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
