"""A recorded RSU stream: the real RSU's ``meta`` and ``bev`` messages of one drive, kept as bytes.

roadside_unit/record.py runs the real roadside network once and writes this file;
roadside_unit/replay.py publishes it again (restamped and re-signed) without the network, and
vehicle_client/listener.py reads from its meta what a vehicle's own checkpoint would tell it
(the model id and grid its fusion expects). Each message is a whole wire message
(docs/PROTOCOL.md), read back with ``decode_message``, so a recording holds nothing the wire
format does not. The file is one msgpack map::

    {"format": "v2i-recording", "version": 1, "meta": <meta message>, "bev": [<bev message>, ...]}
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import msgpack

from shared.wire.codec import WireError
from shared.wire.messages import BevHeader, MetaHeader, decode_message

FORMAT, FORMAT_VERSION = "v2i-recording", 1


@dataclass(frozen=True)
class RecordedFrame:
    header: BevHeader  # as the real RSU made it: its seq and times are replaced at each replay
    payload: bytes  # the codec's output, published as is
    nbytes: int  # the whole signed message as the real RSU sent it


@dataclass(frozen=True)
class Recording:
    meta: MetaHeader
    frames: list[RecordedFrame]

    @property
    def shape(self) -> tuple[int, int, int]:
        c, h, w = self.frames[0].header.shape
        return c, h, w

    def mean_bytes(self) -> float:
        return sum(f.nbytes for f in self.frames) / len(self.frames)


def write_recording(path: Path, meta: bytes, bev: list[bytes]) -> None:
    """``meta``: the RSU's meta message; ``bev``: its BEV messages in order (at least one).
    Written via a temporary file and a rename, so a killed recorder leaves no half file."""
    if not bev:
        raise ValueError("a recording needs at least one BEV message")
    data = msgpack.packb({"format": FORMAT, "version": FORMAT_VERSION, "meta": meta, "bev": bev})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def read_recording(path: Path) -> Recording:
    """The recording at ``path``; ValueError with one line naming the file otherwise."""
    try:
        raw = msgpack.unpackb(Path(path).read_bytes(), raw=False)
    except FileNotFoundError:
        raise ValueError(f"{path}: recording is missing") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except Exception:  # msgpack raises several types
        raise ValueError(f"{path}: not a recording (not msgpack)") from None
    if not isinstance(raw, dict) or raw.get("format") != FORMAT or raw.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path}: not a {FORMAT} file of version {FORMAT_VERSION}")
    bev = raw.get("bev")
    if not isinstance(bev, list) or not bev:
        raise ValueError(f"{path}: the recording holds no BEV message")
    try:
        meta = decode_message(raw.get("meta"))
        frames = [decode_message(m) for m in bev]
    except WireError as exc:
        raise ValueError(f"{path}: a recorded message is not valid: {exc}") from None
    if meta.type != "meta" or any(f.type != "bev" for f in frames):
        raise ValueError(f"{path}: expected one meta message and BEV messages")
    recorded = [
        RecordedFrame(f.header, f.payload, len(m))  # type: ignore[arg-type]
        for f, m in zip(frames, bev, strict=True)
    ]
    return Recording(meta.header, recorded)  # type: ignore[arg-type]
