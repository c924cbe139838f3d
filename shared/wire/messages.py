"""Versioned V2I messages (docs/PROTOCOL.md): a msgpack envelope around a msgpack header.

Every message on the wire is one msgpack map:

    {"v": 2, "type": "bev" | "meta" | "heartbeat" | "tile",
     "header": bin (the msgpack-encoded header map), "payload": bin,
     "auth": {"key_id": bin 8 | nil, "sig": bin 64 | nil}}

The header travels as its own bytes so that a signature can cover exactly what was sent
(``signed_bytes``: version, type, header bytes and payload) without re-encoding anything.
Decoding is for untrusted input: it raises WireError and nothing else.
"""

from __future__ import annotations

import itertools
import math
import reprlib
from typing import Annotated, Literal, NamedTuple

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.geometry import Pose
from shared.geometry.bev import BevGridModel
from shared.io import first_error, one_line
from shared.wire.codec import CodecSpec, WireError
from shared.wire.signing import KEY_ID_BYTES, SIGNATURE_BYTES, Signer, signed_bytes

VERSION = 2
MAX_MESSAGE_SIZE = 8 * 1024 * 1024  # bytes, checked before any parsing
# An 8 MiB document of tiny nested arrays unpacks into ~8M Python objects (over 1 GB, seconds of
# CPU in the Zenoh callback), so each msgpack document (envelope, header) is bounded: entries per
# array or map (the largest field is stats, 256) and arrays plus maps in all (a meta of 64 cameras
# has about 720); together at most MAX_CONTAINERS * MAX_ITEMS objects get built.
MAX_ITEMS = 256
MAX_CONTAINERS = 2048
Kind = Literal["bev", "meta", "heartbeat", "tile"]
KINDS: tuple[str, ...] = ("bev", "meta", "heartbeat", "tile")
WITH_PAYLOAD = ("bev", "tile")  # the other kinds carry an empty payload

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Mat3 = Annotated[list[Vec3], Field(min_length=3, max_length=3)]
UInt64 = Annotated[int, Field(ge=0, le=2**64 - 1)]
MAX_UNIX_US = 4_102_444_800_000_000  # 2100-01-01 in microseconds since the Unix epoch
# a wall-clock time: microseconds since the Unix epoch, from 1970 up to 2100
UnixUs = Annotated[int, Field(ge=0, le=MAX_UNIX_US)]
# One Zenoh key chunk: no '/', no wildcard or reserved characters, no whitespace, not '@...'.
KEY_CHUNK = r"^[^/*$?#@\s][^/*$?#\s]{0,127}$"
Chunk = Annotated[str, Field(pattern=KEY_CHUNK)]


class WireModel(BaseModel):
    """Header schemas: unknown keys are ignored (additive changes keep v = 1), floats finite."""

    model_config = ConfigDict(extra="ignore", frozen=True, allow_inf_nan=False)


class PoseSpec(WireModel):
    """``a_from_b``: p_a = rotation @ p_b + translation (metres); rotation row-major 3x3."""

    rotation: Mat3
    translation: Vec3

    @model_validator(mode="after")
    def _is_rigid(self) -> PoseSpec:
        with np.errstate(all="ignore"):  # hostile values may overflow the orthonormality check
            rigid = self.to_pose().is_valid()
        if not rigid:
            raise ValueError("rotation is not orthonormal with determinant +1")
        return self

    def to_pose(self) -> Pose:
        return Pose(self.rotation, self.translation)

    @staticmethod
    def of(pose: Pose) -> PoseSpec:
        return PoseSpec(**pose.to_dict())


class GridSpec(BevGridModel):
    """A BEV grid (shared.geometry.BevGrid) in a header: the config schema, read as headers are."""

    model_config = WireModel.model_config

    @model_validator(mode="after")
    def _has_a_size(self) -> GridSpec:
        # finite extents can still sum, or divide by a tiny resolution, to infinity: a tile or meta
        # header would then decode to a grid whose (H, W) cannot be computed
        cells = ((self.front + self.rear) / self.resolution, (self.left + self.right) / self.resolution)
        if not all(math.isfinite(n) for n in cells):
            raise ValueError("the grid's size in cells is not finite")
        return self


class CameraSpec(WireModel):
    name: str = Field(min_length=1, max_length=128)
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    intrinsics: Mat3
    camera_from_world: PoseSpec


class BevHeader(WireModel):
    """Header of a ``bev`` message; the payload is the tensor encoded as ``codec`` says."""

    rsu_id: Chunk
    seq: UInt64 = Field(description="per-RSU counter, +1 per BEV message")
    capture_ts_us: UnixUs = Field(description="camera capture time, microseconds since the Unix epoch")
    send_ts_us: UnixUs = Field(description="publish time, microseconds since the Unix epoch")
    grid: GridSpec
    world_from_grid: PoseSpec
    codec: CodecSpec
    shape: Annotated[list[Annotated[int, Field(ge=1)]], Field(min_length=3, max_length=3)]
    stages_ms: Annotated[dict[str, float], Field(max_length=32)] = Field(
        default_factory=dict, description="optional RSU-side stage durations (load, encode, codec) in ms"
    )

    @model_validator(mode="after")
    def _shape_matches_grid(self) -> BevHeader:
        if tuple(self.shape[1:]) != self.grid.to_grid().shape:
            raise ValueError(
                f"shape {self.shape} does not match the grid's (H, W) {self.grid.to_grid().shape}"
            )
        channels = self.shape[0]  # checked for dense messages too: the vehicle reads that channel
        if not -channels <= self.codec.confidence_channel < channels:
            raise ValueError(
                f"confidence_channel {self.codec.confidence_channel} is out of range for {channels} channels"
            )
        return self


class MetaHeader(WireModel):
    """Header of a ``meta`` message (calibration and metadata); the payload is empty."""

    rsu_id: Chunk
    region: Chunk
    grid: GridSpec
    world_from_grid: PoseSpec
    cameras: Annotated[list[CameraSpec], Field(max_length=64)]
    model_id: str = Field(max_length=256, description="model / checkpoint identifier")
    codec: CodecSpec = Field(description="the codec BEV messages use by default")
    rate_hz: float = Field(gt=0, description="nominal BEV publish rate")


class HeartbeatHeader(WireModel):
    """Header of a ``heartbeat`` message; the payload is empty."""

    rsu_id: Chunk
    seq: UInt64
    ts_us: UnixUs = Field(description="microseconds since the Unix epoch")
    status: str = Field(max_length=256)
    stats: Annotated[dict[str, int | float], Field(max_length=256)] = Field(default_factory=dict)


class TileHeader(WireModel):
    """Header of a ``tile`` message, the RSU's ground tile (shared/pipeline/ground_tile.py); the
    payload is one 8-bit greyscale PNG of the grid's (H, W) cells (shared/wire/tile.py)."""

    rsu_id: Chunk
    seq: UInt64 = Field(description="the seq of the camera frame the tile was rendered from")
    capture_ts_us: UnixUs = Field(description="when those cameras captured it, µs since the Unix epoch")
    grid: GridSpec = Field(description="the tile's cells: the RSU grid's extent at the tile's resolution")
    world_from_grid: PoseSpec
    encoding: Literal["png"] = "png"


Header = BevHeader | MetaHeader | HeartbeatHeader | TileHeader
HEADERS: dict[str, type[WireModel]] = {
    "bev": BevHeader,
    "meta": MetaHeader,
    "heartbeat": HeartbeatHeader,
    "tile": TileHeader,
}


class Auth(WireModel):
    """Envelope authentication: the signer's 8-byte key id and its 64-byte ECDSA P-256 signature
    (r || s) of the message's ``signed_bytes`` (shared/wire/signing.py); both None: unsigned."""

    key_id: bytes | None = Field(None, min_length=KEY_ID_BYTES, max_length=KEY_ID_BYTES)
    sig: bytes | None = Field(None, min_length=SIGNATURE_BYTES, max_length=SIGNATURE_BYTES)

    @model_validator(mode="after")
    def _both_or_neither(self) -> Auth:
        if (self.key_id is None) != (self.sig is None):
            raise ValueError("key_id and sig must both be set or both be nil")
        return self


class Envelope(NamedTuple):
    """A message opened as far as its signature needs: the header still as bytes, unread."""

    type: str
    header_bytes: bytes
    payload: bytes
    auth: Auth

    def signed(self) -> bytes:
        """The bytes its signature covers (``signed_bytes``)."""
        return signed_bytes(VERSION, self.type, self.header_bytes, self.payload)


class Decoded(NamedTuple):
    type: str
    header: Header
    payload: bytes
    auth: Auth
    header_bytes: bytes  # the header exactly as received: what a signature covers

    def signed(self) -> bytes:
        """The bytes its signature covers (``signed_bytes``)."""
        return signed_bytes(VERSION, self.type, self.header_bytes, self.payload)


def encode_header(header: WireModel) -> bytes:
    """The header's canonical msgpack bytes: a map in schema field order, floats as float64."""
    return msgpack.packb(header.model_dump(mode="python"), use_bin_type=True)


def encode_message(
    kind: str,
    header_model: WireModel,
    payload: bytes = b"",
    signer: Signer | None = None,
    max_size: int = MAX_MESSAGE_SIZE,
) -> bytes:
    """One envelope, signed by ``signer`` if given (else unsigned). Raises WireError on a
    kind/header mismatch, bad payload or oversize."""
    if kind not in HEADERS or not isinstance(header_model, HEADERS[kind]):
        raise WireError("bad_type", f"kind '{kind}' does not take a {type(header_model).__name__}")
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise WireError("bad_payload", f"payload must be bytes, got {type(payload).__name__}")
    if kind not in WITH_PAYLOAD and len(payload):
        raise WireError("bad_payload", f"'{kind}' messages carry no payload, got {len(payload)} bytes")
    header, payload = encode_header(header_model), bytes(payload)
    auth = {"key_id": None, "sig": None}
    if signer is not None:
        auth = {"key_id": signer.key_id, "sig": signer.sign(signed_bytes(VERSION, kind, header, payload))}
    envelope = {"v": VERSION, "type": kind, "header": header, "payload": payload, "auth": auth}
    data = msgpack.packb(envelope, use_bin_type=True)
    if len(data) > max_size:
        raise WireError("too_large", f"message is {len(data)} bytes, limit {max_size}")
    return data


def _unpack(data: bytes, reason: str, what: str) -> dict:
    containers = itertools.count(1)

    def counted(obj: list | dict) -> list | dict:
        if next(containers) > MAX_CONTAINERS:
            raise ValueError(f"more than {MAX_CONTAINERS} arrays and maps")
        return obj

    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            use_list=True,
            strict_map_key=True,
            timestamp=0,
            max_array_len=MAX_ITEMS,
            max_map_len=MAX_ITEMS,
            list_hook=counted,
            object_hook=counted,
        )
    except Exception as exc:  # msgpack raises several types (ExtraData, FormatError, ValueError, ...)
        raise WireError(reason, f"{what} is not valid msgpack ({one_line(exc)})") from None
    if not isinstance(obj, dict):
        raise WireError(reason, f"{what} is a msgpack {type(obj).__name__}, expected a map")
    return obj


def _validate(schema: type[WireModel], obj: object, reason: str, what: str) -> WireModel:
    try:
        return schema.model_validate(obj, strict=True)
    except ValidationError as exc:
        where, msg, _ = first_error(exc)
        raise WireError(reason, f"{what} field '{where}': {one_line(msg)}") from None
    except Exception as exc:  # a validator tripping on hostile input
        raise WireError(reason, f"{what} is invalid ({one_line(exc)})") from None


def decode_message(data: bytes, max_size: int = MAX_MESSAGE_SIZE) -> Decoded:
    """Untrusted bytes -> Decoded; raises only WireError (reason names the failing stage).

    The BEV payload is returned still encoded: decode it with
    ``decode_tensor(d.payload, d.header.codec, d.header.shape)``.
    """
    return read_header(open_envelope(data, max_size))


def open_envelope(data: bytes, max_size: int = MAX_MESSAGE_SIZE) -> Envelope:
    """Untrusted bytes -> the Envelope, its header unread: what a receiver verifies the signature
    of before it parses anything else (``read_header``). Raises only WireError."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError("not_msgpack", f"message must be bytes, got {type(data).__name__}")
    if len(data) > max_size:
        raise WireError("too_large", f"message is {len(data)} bytes, limit {max_size}")
    env = _unpack(bytes(data), "not_msgpack", "message")
    version = env.get("v")
    if type(version) is not int or version != VERSION:
        raise WireError(
            "bad_version", f"version {one_line(reprlib.repr(version))[:40]} is not supported (want {VERSION})"
        )
    kind = env.get("type")
    if not isinstance(kind, str) or kind not in HEADERS:
        raise WireError(
            "bad_type", f"message type {one_line(reprlib.repr(kind))[:40]} is not one of {', '.join(KINDS)}"
        )
    header_bytes = env.get("header")
    if not isinstance(header_bytes, bytes):
        raise WireError("bad_header", f"'header' must be msgpack bin, got {type(header_bytes).__name__}")
    auth = _validate(Auth, env.get("auth"), "bad_header", "auth")
    payload = env.get("payload")
    if not isinstance(payload, bytes):
        raise WireError("bad_payload", f"'payload' must be msgpack bin, got {type(payload).__name__}")
    if kind not in WITH_PAYLOAD and payload:
        raise WireError("bad_payload", f"'{kind}' messages carry no payload, got {len(payload)} bytes")
    return Envelope(kind, header_bytes, payload, auth)  # type: ignore[arg-type]


def read_header(env: Envelope) -> Decoded:
    """An opened envelope -> Decoded, its header parsed and validated; raises only WireError."""
    header = _validate(
        HEADERS[env.type],
        _unpack(env.header_bytes, "bad_header", "header"),
        "bad_header",
        f"{env.type} header",
    )
    return Decoded(env.type, header, env.payload, env.auth, env.header_bytes)  # type: ignore[arg-type]
