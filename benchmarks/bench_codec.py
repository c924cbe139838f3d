"""What the codec costs in accuracy and saves in bytes (goal: <= 40 KB a frame, mAP within 1.0
of uncompressed features), and how long it takes to encode and decode on the RSU and vehicle.

Evaluates a V&I checkpoint on a val split with every RSU message sent through each codec
setting (encode -> bytes -> decode, exactly as on the wire), side by side in one run.

    python -m benchmarks.bench_codec --checkpoint checkpoints/tiny-vi.pt --data data/tiny [--limit 120]
    python -m benchmarks.bench_codec --drive --record codec-drive

--drive scores the system benchmark's 16-frame drive instead (benchmarks/drive.py), offline:
the same frames bench_system runs through the real processes, so the two can be compared.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from benchmarks.common import record
from benchmarks.drive import make_drive
from shared.training.evaluate import run_evaluation
from shared.wire import DEFAULT_CODEC, CodecSpec

SETTINGS = {
    "fp32": CodecSpec(quant="fp32", compression="none"),
    "fp16+zstd": CodecSpec(quant="fp16", compression="zstd"),
    "int8+zstd": CodecSpec(quant="int8", compression="zstd"),
    "int8+zstd19": CodecSpec(quant="int8", compression="zstd", level=19),
    "default: int8+delta+zstd6": DEFAULT_CODEC,
    "int8+sparse0.2+zstd": CodecSpec(quant="int8", sparse_threshold=0.2, compression="zstd"),
    "int8+sparse0.3+zstd": CodecSpec(quant="int8", sparse_threshold=0.3, compression="zstd"),
    "int8+sparse0.5+zstd": CodecSpec(quant="int8", sparse_threshold=0.5, compression="zstd"),
    "fp16+sparse0.5+lz4": CodecSpec(quant="fp16", sparse_threshold=0.5, compression="lz4"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("checkpoints/tiny-vi.pt"))
    parser.add_argument("--data", type=Path, default=Path("data/tiny"))
    parser.add_argument(
        "--limit", type=int, default=120, help="val samples (the same ones for every setting)"
    )
    parser.add_argument("--drive", action="store_true", help="the system benchmark's drive, not --data")
    parser.add_argument("--record", default="codec", help="results/<name>.json to write")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        data, split, limit = args.data, "val", args.limit
        if args.drive:  # its frames are the first train samples
            data, split, limit = make_drive(Path(tmp) / "drive"), "train", 16
        for name, spec in SETTINGS.items():
            m = run_evaluation(
                args.checkpoint,
                data,
                "vi",
                Path(tmp) / name,
                split=split,
                pictures=0,
                limit=limit,
                progress=False,
                codec=spec,
            )
            rows.append(
                {
                    "setting": name,
                    "codec": spec.model_dump(mode="json"),
                    "mAP": round(m["mAP"], 2),
                    "payload_bytes": m["payload_bytes_per_message"],
                    "encode_ms": m["codec_ms"]["encode_ms"],
                    "decode_ms": m["codec_ms"]["decode_ms"],
                    "profile": m["profile"],
                }
            )
            kb, times = m["payload_bytes_per_message"] / 1e3, m["codec_ms"]
            print(
                f"{name:<28} {kb:8.1f} KB/message   mAP {m['mAP']:6.2f}   encode {times['encode_ms']:6.1f} ms"
                f"   decode {times['decode_ms']:5.1f} ms"
            )
    base = rows[0]["mAP"]
    for r in rows:
        r["mAP_drop"] = round(base - r["mAP"], 2)
        r["meets_goal"] = r["payload_bytes"] <= 40_000 and r["mAP_drop"] <= 1.0
    path = record(
        args.record,
        {
            "checkpoint": str(args.checkpoint),
            "data": "the system benchmark's drive" if args.drive else str(args.data),
            "split": split,
            "samples": limit,
            "goal": "<= 40 KB per message and mAP within 1.0 of fp32",
            "rows": rows,
        },
    )
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
