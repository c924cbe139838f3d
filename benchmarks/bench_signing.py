"""What signing and verifying an RSU message costs (ECDSA P-256 / SHA-256, shared/wire/signing.py),
next to what the codec costs for the same message (benchmarks/results/codec-drive.json).

    python -m benchmarks.bench_signing [--repeats 300]

A signature's cost depends on the bytes signed only through SHA-256, so each message type is
timed at the size the other benchmarks measured for it: the default codec's mean BEV message on
the system benchmark's drive, the ground tile's median and the header-only messages. Sign and
verify run on one thread; the medians are recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from benchmarks.common import RESULTS, record
from shared.wire.signing import Signer, generate_key, signed_bytes, verify

HEADER_BYTES = 422  # a bev header (docs/PROTOCOL.md)


def message_sizes(default: dict) -> dict[str, int]:
    """Payload bytes per message type: the default codec's row of codec-drive.json, and the tile
    benchmark's latest result."""
    tile = json.loads((RESULTS / "tile.json").read_text())
    bev, tile_png = int(default["payload_bytes"]), int(tile["bytes"]["p50"])
    return {"bev": bev, "tile": tile_png, "heartbeat": 0, "meta": 0}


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
    signer = Signer(generate_key())
    public = signer.private_key.public_key()
    drive = json.loads((RESULTS / "codec-drive.json").read_text())
    codec = next(r for r in drive["rows"] if r["setting"].startswith("default"))
    rows = []
    for kind, size in message_sizes(codec).items():
        data = signed_bytes(2, kind, os.urandom(HEADER_BYTES), os.urandom(size))
        sig = signer.sign(data)
        assert verify(public, data, sig)
        sign_ms = median_ms(lambda d=data: signer.sign(d), args.repeats)
        verify_ms = median_ms(lambda d=data, s=sig: verify(public, d, s), args.repeats)
        rows.append({"type": kind, "payload_bytes": size, "sign_ms": sign_ms, "verify_ms": verify_ms})
        print(f"{kind:<10} {size / 1e3:7.1f} KB   sign {sign_ms:.3f} ms   verify {verify_ms:.3f} ms")
    bev = rows[0]
    total = codec["encode_ms"] + codec["decode_ms"] + bev["sign_ms"] + bev["verify_ms"]
    print(
        f"bev: codec encode {codec['encode_ms']} + sign {bev['sign_ms']} + verify {bev['verify_ms']}"
        f" + codec decode {codec['decode_ms']} = {total:.2f} ms (goal <= 2 ms)"
    )
    path = record(
        args.record,
        {
            "threads": 1,
            "repeats": args.repeats,
            "rows": rows,
            "bev_with_codec_ms": {
                "codec_encode": codec["encode_ms"],
                "sign": bev["sign_ms"],
                "verify": bev["verify_ms"],
                "codec_decode": codec["decode_ms"],
                "total": round(total, 3),
                "codec_from": f"codec-drive.json at {drive['commit']}",
                "goal_ms": 2.0,
            },
        },
    )
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
