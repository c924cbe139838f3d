"""What signing and verifying an RSU message costs (ECDSA P-256 / SHA-256, shared/wire/signing.py),
and the whole path of a BEV message with it: codec, sign and serialize on the RSU, parse, verify
and decode on the vehicle (goal: <= 2 ms together).

    python -m benchmarks.bench_signing [--repeats 300]

A signature's cost depends on the bytes signed only through SHA-256, so each message type is
timed at the size the other benchmarks measured for it: the default codec's BEV message on the
system benchmark's drive, the ground tile's median and the header-only messages. The path is
timed on that drive's real RSU messages (benchmarks/drive.py), codec setting by codec setting,
side by side. Everything runs on one thread; the medians are recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import RESULTS, record
from benchmarks.drive import make_drive, rsu_tensors
from shared.checkpoint import read_checkpoint
from shared.geometry import Pose
from shared.wire import (
    DEFAULT_CODEC,
    BevHeader,
    CodecSpec,
    GridSpec,
    PoseSpec,
    decode_message,
    decode_tensor,
    encode_message,
    encode_tensor,
)
from shared.wire.signing import Signer, generate_key, signed_bytes, verify

HEADER_BYTES = 422  # a bev header (docs/PROTOCOL.md)
CHECKPOINT = Path("checkpoints/tiny-vi.pt")
SETTINGS = {
    "default: int8+delta+zstd6": DEFAULT_CODEC,
    "int8+delta+zstd1": DEFAULT_CODEC.model_copy(update={"level": 1}),
    "int8+delta+zstd3": DEFAULT_CODEC.model_copy(update={"level": 3}),
    "int8+zstd3": CodecSpec(quant="int8", compression="zstd"),
}


def message_sizes(bev_bytes: int) -> dict[str, int]:
    """Payload bytes per message type: the default codec's BEV message, and the tile benchmark's
    latest result."""
    tile = json.loads((RESULTS / "tile.json").read_text())
    return {"bev": bev_bytes, "tile": int(tile["bytes"]["p50"]), "heartbeat": 0, "meta": 0}


def message_path(tensors: list[np.ndarray], spec: CodecSpec, signer: Signer, repeats: int) -> dict:
    """One codec setting's path for each tensor: RSU (codec, header, sign, serialize) and vehicle
    (parse, verify, decode), median ms over the tensors' medians, and the mean message bytes."""
    grid = GridSpec.of(read_checkpoint(CHECKPOINT).network.rsu_bev.to_grid())
    public = signer.private_key.public_key()

    def rsu(x: np.ndarray) -> bytes:
        payload, codec = encode_tensor(x, spec)
        header = BevHeader(
            rsu_id="rsu-bench",
            seq=1,
            capture_ts_us=1_800_000_000_000_000,
            send_ts_us=1_800_000_000_001_000,
            grid=grid,
            world_from_grid=PoseSpec.of(Pose.identity()),
            codec=codec,
            shape=list(x.shape),
        )
        return encode_message("bev", header, payload, signer=signer)

    def vehicle(data: bytes) -> np.ndarray:
        msg = decode_message(data)
        assert verify(public, msg.signed(), msg.auth.sig)
        return decode_tensor(msg.payload, msg.header.codec, msg.header.shape)

    messages = [rsu(x) for x in tensors]
    rsu_ms = statistics.median(median_ms(lambda x=x: rsu(x), repeats) for x in tensors)
    vehicle_ms = statistics.median(median_ms(lambda d=d: vehicle(d), repeats) for d in messages)
    return {
        "bytes": round(float(np.mean([len(m) for m in messages]))),
        "rsu_ms": round(rsu_ms, 3),
        "vehicle_ms": round(vehicle_ms, 3),
        "total_ms": round(rsu_ms + vehicle_ms, 3),
    }


def median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return round(statistics.median(times), 4)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--record", default="signing", help="results/<name>.json to write")
    args = parser.parse_args()
    torch.set_num_threads(1)
    signer = Signer(generate_key())
    public = signer.private_key.public_key()
    with tempfile.TemporaryDirectory() as tmp:
        tensors = rsu_tensors(make_drive(Path(tmp) / "data"), CHECKPOINT)
    paths = {}
    for name, spec in SETTINGS.items():
        paths[name] = {"codec": spec.model_dump(), **message_path(tensors, spec, signer, args.repeats // 10)}
        p = paths[name]
        print(
            f"{name:<28} {p['bytes'] / 1e3:5.1f} KB  RSU {p['rsu_ms']:.2f} ms"
            f" + vehicle {p['vehicle_ms']:.2f} ms = {p['total_ms']:.2f} ms (goal <= 2)"
        )
    rows = []
    default_bytes = paths["default: int8+delta+zstd6"]["bytes"]
    for kind, size in message_sizes(default_bytes).items():
        data = signed_bytes(2, kind, os.urandom(HEADER_BYTES), os.urandom(size))
        sig = signer.sign(data)
        assert verify(public, data, sig)
        sign_ms = median_ms(lambda d=data: signer.sign(d), args.repeats)
        verify_ms = median_ms(lambda d=data, s=sig: verify(public, d, s), args.repeats)
        rows.append({"type": kind, "payload_bytes": size, "sign_ms": sign_ms, "verify_ms": verify_ms})
        print(f"{kind:<10} {size / 1e3:7.1f} KB   sign {sign_ms:.3f} ms   verify {verify_ms:.3f} ms")
    result = {"threads": 1, "repeats": args.repeats, "rows": rows, "message_path": paths, "goal_ms": 2.0}
    path = record(args.record, result)
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
