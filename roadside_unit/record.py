"""Record an RSU's stream once: the real roadside network on a drive, its messages kept as bytes.

The frames go through the real RSU's own code (roadside_unit/service.py ``Rsu``: cameras ->
model -> codec -> header -> envelope), one after the other as fast as it runs, with no Zenoh
session; its meta is the one it would serve. roadside_unit/replay.py then publishes the
recording at the drive's rate without torch or the network, which is what lets many RSUs run
on a small machine (benchmarks/bench_scale.py).

    python -m roadside_unit.record --data DIR --checkpoint CKPT [--sequence SEQ] --out FILE
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pydantic import ValidationError

from roadside_unit.config import RsuConfig
from roadside_unit.service import Rsu
from shared.checkpoint import CheckpointError
from shared.data.format import DatasetError
from shared.data.replay import now_us
from shared.io import fail, validation_message
from shared.wire.recording import write_recording


def record(cfg: RsuConfig, out: Path, frames: int | None = None) -> Path:
    """The first ``frames`` frames of ``cfg``'s drive (None: all) -> the recording at ``out``.
    Unsigned unless ``cfg.key`` is set: the replay signs every message again anyway."""
    rsu = Rsu(cfg)
    first_us, start_us = rsu.samples[0].roadside[0].view.timestamp_us, now_us()
    messages = []
    for seq, sample in enumerate(rsu.samples[:frames]):
        # stamped as if captured live from now on: a replay replaces the stamps anyway
        capture_us = start_us + sample.roadside[0].view.timestamp_us - first_us
        header, payload, _ = rsu.encode_frame(sample, seq, capture_us)
        messages.append(rsu.message(header, payload))
    write_recording(out, rsu.meta_bytes(), messages)
    return out


def parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m roadside_unit.record", description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True, help="dataset folder")
    p.add_argument("--checkpoint", type=Path, required=True, help="a V&I checkpoint (its RSU half runs)")
    p.add_argument("--sequence", help="drive (default: the first val drive)")
    p.add_argument("--frames", type=int, help="record only the first N frames")
    p.add_argument("--out", type=Path, required=True, help="the recording file to write")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    if args.frames is not None and args.frames < 1:
        return fail(f"--frames must be >= 1, got {args.frames}")
    try:
        cfg = RsuConfig(data=args.data, checkpoint=args.checkpoint, sequence=args.sequence)
        out = record(cfg, args.out, args.frames)
    except ValidationError as exc:
        return fail(validation_message(exc, "record"))
    except (ValueError, OSError, DatasetError, CheckpointError) as exc:
        return fail(str(exc).splitlines()[0])
    print(f"recorded to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
