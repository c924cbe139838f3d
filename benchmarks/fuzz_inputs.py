"""The valid messages each fuzz run starts from and the mutations applied to them, shared by
benchmarks/bench_fuzz.py (its choices from a seeded Random) and tests/test_fuzz_*.py (theirs drawn
by hypothesis, which shrinks a failing input to its simplest form).

The seeds are made by the project's encoders: a message of each type, the bev ones under several
codec settings, and those signed by a fixed key that a trust store of the gate's holds. A
mutation changes a seed once: bytes flipped, cut or appended, random bytes, or a field of the
envelope or the header replaced by a wrong-typed, boundary, non-finite or nudged value, or
removed. What is done to a tensor payload inside its frame is benchmarks/fuzz_tensors.py's.
"""

from __future__ import annotations

import copy
import functools
import itertools
import math
import operator
import random
from collections.abc import Callable, Sequence
from datetime import UTC, datetime, timedelta
from typing import Protocol, TypeVar

import msgpack
import numpy as np
from cryptography.exceptions import UnsupportedAlgorithm
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.utils import decode_dss_signature

from shared.geometry import BevGrid, Pose
from shared.wire import (
    DEFAULT_CODEC,
    BevHeader,
    CameraSpec,
    CodecSpec,
    GridSpec,
    HeartbeatHeader,
    MetaHeader,
    PoseSpec,
    TileHeader,
    decode_message,
    encode_message,
    encode_tensor,
    encode_tile,
)
from shared.wire.signing import COORDINATE_BYTES, Signer, public_pem
from shared.wire.trust import KeyEntry, RsuEntry, TrustStore, TrustStoreFile

T = TypeVar("T")


# ---------------------------------------------------------------------------- choices


class Choices(Protocol):
    """Where a mutation's choices come from: a seeded Random (``Seeded``) in the benchmark,
    hypothesis's draws in the tests (tests/fuzzing.py ``Drawn``)."""

    def integer(self, lo: int, hi: int) -> int: ...

    def pick(self, options: Sequence[T]) -> T: ...

    def raw(self, size: int) -> bytes: ...


class Seeded:
    def __init__(self, seed: str) -> None:
        self.rng = random.Random(seed)  # a str seed hashes the same in every process

    def integer(self, lo: int, hi: int) -> int:
        return self.rng.randint(lo, hi)

    def pick(self, options: Sequence[T]) -> T:
        return options[self.rng.randrange(len(options))]

    def raw(self, size: int) -> bytes:
        return self.rng.randbytes(size)


# ---------------------------------------------------------------------------- valid inputs

GRID = GridSpec.of(BevGrid(4.0, 4.0, 4.0, 4.0, 1.0))  # 8 x 8 cells around the grid origin
SHAPE = (4, 8, 8)
TILE_GRID = GridSpec.of(BevGrid(4.0, 4.0, 4.0, 4.0, 0.5))  # 16 x 16 cells
RSU, REGION = "rsu-a", "demo"
CAPTURE_US = 1_700_000_000_000_000
POSE = PoseSpec.of(Pose.planar(1.0, -0.5, 0.3))
EGO_XY = np.array([1.5, -0.5])  # inside GRID as POSE places it
LEVELS = {"none": 0, "zstd": 3, "lz4": 0}


def codec_settings() -> dict[str, CodecSpec]:
    """Every quantization, dense and sparse, under every compression, and the int8 deltas."""
    out = {}
    for quant, sparse, compression in itertools.product(("fp32", "fp16", "int8"), (None, 0.5), LEVELS):
        name = f"{quant}{'+sparse' if sparse is not None else ''}/{compression}"
        out[name] = CodecSpec(
            quant=quant, sparse_threshold=sparse, compression=compression, level=LEVELS[compression]
        )
    for compression in LEVELS:
        out[f"int8+delta/{compression}"] = CodecSpec(
            quant="int8", delta="rows+cols", compression=compression, level=LEVELS[compression]
        )
    return out


CODECS = codec_settings()


def features(seed: int = 0) -> np.ndarray:
    """A SHAPE float32 tensor; its last channel, the confidence logit, is >= 0 on about half the
    cells, so a sparse message keeps some cells and drops others."""
    return np.random.default_rng(seed).standard_normal(SHAPE).astype(np.float32)


def unpack(data: bytes) -> object:
    return msgpack.unpackb(data, raw=False, strict_map_key=False)


def pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def bev_message(spec: CodecSpec, seq: int = 0) -> bytes:
    payload, codec = encode_tensor(features(seq), spec)
    header = BevHeader(
        rsu_id=RSU,
        seq=seq,
        capture_ts_us=CAPTURE_US,
        send_ts_us=CAPTURE_US + 2_000,
        grid=GRID,
        world_from_grid=POSE,
        codec=codec,
        shape=list(SHAPE),
        stages_ms={"encode": 1.5, "codec": 0.25},
    )
    return encode_message("bev", header, payload)


def meta_message() -> bytes:
    camera = CameraSpec(
        name="front",
        width=96,
        height=64,
        intrinsics=[[80.0, 0.0, 48.0], [0.0, 80.0, 32.0], [0.0, 0.0, 1.0]],
        camera_from_world=POSE,
    )
    header = MetaHeader(
        rsu_id=RSU,
        region=REGION,
        grid=GRID,
        world_from_grid=POSE,
        cameras=[camera, camera.model_copy(update={"name": "rear"})],
        model_id="tiny-vi",
        codec=DEFAULT_CODEC,
        rate_hz=10.0,
    )
    return encode_message("meta", header)


def heartbeat_message() -> bytes:
    stats = {"sent": 412, "fps": 9.8}
    return encode_message(
        "heartbeat", HeartbeatHeader(rsu_id=RSU, seq=7, ts_us=CAPTURE_US, status="ok", stats=stats)
    )


def tile_message() -> bytes:
    tile = np.random.default_rng(0).integers(1, 256, TILE_GRID.to_grid().shape).astype(np.uint8)
    tile[:, :4] = 0  # cells no camera sees
    header = TileHeader(rsu_id=RSU, seq=3, capture_ts_us=CAPTURE_US, grid=TILE_GRID, world_from_grid=POSE)
    return encode_message("tile", header, encode_tile(tile))


def with_auth(data: bytes) -> bytes:
    """``data`` carrying an auth of the signed shape (8-byte key id, 64-byte signature): decoders
    check its form, the trust store its truth (shared/wire/trust.py), and fixed bytes keep the run
    reproducible (a real ECDSA signature differs every time)."""
    env = unpack(data)
    env["auth"] = {"key_id": bytes(range(8)), "sig": bytes(range(64))}
    return pack(env)


@functools.cache
def seeds() -> dict[str, tuple[bytes, ...]]:
    """Valid messages of each type, made by the project's encoders."""
    bev = [
        bev_message(CODECS[name], seq)
        for seq, name in enumerate(("fp16/zstd", "int8+sparse/lz4", "fp32/none"))
    ]
    kinds = {
        "bev": [*bev, bev_message(DEFAULT_CODEC, 3)],
        "meta": [meta_message()],
        "heartbeat": [heartbeat_message()],
        "tile": [tile_message()],
    }
    return {kind: (*messages, with_auth(messages[0])) for kind, messages in kinds.items()}


# ---------------------------------------------------------------------------- signed inputs

GATE_KEY = ec.derive_private_key(0x5EED, ec.SECP256R1())  # fixed: the same key id on every run
ARRIVAL_US = CAPTURE_US + 50_000  # the gate's clock as a message arrives: 50 ms after its capture


class Reproducible(Signer):
    """Signs by RFC 6979 where the library can (the same bytes, the same signature), so that every
    run mutates the same signed messages."""

    def sign(self, data: bytes) -> bytes:
        try:
            algorithm = ec.ECDSA(hashes.SHA256(), deterministic_signing=True)
        except (TypeError, UnsupportedAlgorithm):  # an older cryptography or OpenSSL: a random nonce
            return super().sign(data)
        r, s = decode_dss_signature(self.private_key.sign(data, algorithm))
        return r.to_bytes(COORDINATE_BYTES, "big") + s.to_bytes(COORDINATE_BYTES, "big")


@functools.cache
def signed_seeds() -> tuple[bytes, ...]:
    """The bev seeds (but the one of a made-up auth), signed by GATE_KEY."""
    signer = Reproducible(GATE_KEY)
    decoded = [decode_message(data) for data in seeds()["bev"][:-1]]
    return tuple(encode_message("bev", msg.header, msg.payload, signer=signer) for msg in decoded)


@functools.cache
def trust_store() -> TrustStore:
    """GATE_KEY, trusted for RSU in REGION from a day before CAPTURE_US to a day after."""
    capture = datetime.fromtimestamp(CAPTURE_US / 1e6, UTC)
    entry = KeyEntry(
        public_key=public_pem(GATE_KEY.public_key()),
        not_before=capture - timedelta(days=1),
        not_after=capture + timedelta(days=1),
        regions=[REGION],
    )
    return TrustStore.of(TrustStoreFile(rsus={RSU: RsuEntry(keys=[entry])}), "the fuzz trust store")


# ---------------------------------------------------------------------------- mutations

NAN, INF = float("nan"), float("inf")
# wrong types, boundaries, non-finite floats, and strings every decoder knows in some other field
# fmt: off
HOSTILE: tuple = (
    None, True, False, 0, 1, -1, 2, 3, 255, 2**31, 2**63 - 1, 2**64 - 1, -(2**63),
    0.0, -0.0, 0.5, 1.5, -1.5, 1e308, -1e308, 5e-324, NAN, INF, -INF,
    "", "x", "bev", "tile", "fp16", "int8", "zstd", "lz4", "none", "rows+cols", "png", "a/b", "@x", "x" * 300,
    b"", bytes(8), bytes(64), [], [1], [1, 2, 3], [[1.0, 0.0, 0.0]] * 3, {}, {"x": 1},
    msgpack.ExtType(1, b"x"), msgpack.Timestamp(0, 0),
)
# fmt: on
REMOVE = object()  # put at a place: the place is removed


def flip_bytes(c: Choices, data: bytes) -> bytes:
    if not data:
        return c.raw(c.integer(1, 8))
    buf = bytearray(data)
    for _ in range(c.integer(1, 8)):
        buf[c.integer(0, len(buf) - 1)] = c.integer(0, 255)
    return bytes(buf)


def truncate(c: Choices, data: bytes) -> bytes:
    return data[: c.integer(0, max(len(data) - 1, 0))]


def extend(c: Choices, data: bytes) -> bytes:
    return data + c.raw(c.integer(1, 16))


def random_bytes(c: Choices, data: bytes) -> bytes:
    return c.raw(c.integer(0, 512))


BYTE_MUTATIONS = (flip_bytes, truncate, extend, random_bytes)


def mutate_bytes(c: Choices, data: bytes) -> bytes:
    return c.pick(BYTE_MUTATIONS)(c, data)


def nudges(value: object) -> list:
    """``value`` moved a little, the wrong values closest to valid ones: a number off by one, negated,
    scaled or of the other numeric type; a string, bytes or list one item longer or shorter or of
    another type; a map with a key more or less."""
    if isinstance(value, bool):
        return [not value, int(value)]
    if isinstance(value, int):
        moved = (value - 1, value + 1, -value, value * 2**32)
        return [float(value), *(n for n in moved if -(2**63) <= n < 2**64)]  # msgpack's int range
    if isinstance(value, float):
        as_int = [int(value)] if math.isfinite(value) else []
        return [-value, value * 1e300, value + 1.0, value / 3, *as_int]
    if isinstance(value, str):
        return [value + "x", value[:-1], value.upper(), value.encode()]
    if isinstance(value, bytes):
        return [value[:-1], value + b"\0", value.decode("latin-1")]
    if isinstance(value, list):
        return [value[:-1], value + value[-1:], [value], value[::-1]] if value else [[None]]
    if isinstance(value, dict):
        return [dict(list(value.items())[1:]), {**value, "x": 1}, list(value.values())]
    return list(HOSTILE)


def wrong_value(c: Choices, value: object) -> object:
    return c.pick(HOSTILE) if c.integer(0, 1) else c.pick(nudges(value))


def places(obj: object, prefix: tuple = ()) -> list[tuple]:
    """Every place in a decoded msgpack value, as the path of map keys and list indices to it."""
    out = [prefix]
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for key, value in items:
        out += places(value, (*prefix, key))
    return out


def at(obj: object, path: tuple) -> object:
    return functools.reduce(operator.getitem, path, obj)


def placed(obj: object, path: tuple, value: object) -> object:
    """A copy of ``obj`` with ``value`` at ``path`` (the whole for ``()``; REMOVE: the place removed)."""
    if not path:
        return value
    obj = copy.deepcopy(obj)
    parent = at(obj, path[:-1])
    if value is REMOVE:
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    return obj


def edit(c: Choices, obj: object) -> object:
    """``obj`` with one place in it (the whole included) given a wrong value, or removed."""
    path = c.pick(places(obj))
    return placed(obj, path, REMOVE if path and c.integer(0, 4) == 0 else wrong_value(c, at(obj, path)))


def in_envelope(data: bytes, field: str, change: Callable[[object], object]) -> bytes:
    env = unpack(data)
    env[field] = change(env[field])
    return pack(env)


def mutate_envelope(c: Choices, data: bytes) -> bytes:
    return pack(edit(c, unpack(data)))


def mutate_header(c: Choices, data: bytes) -> bytes:
    return in_envelope(data, "header", lambda header: pack(edit(c, unpack(header))))


def mutate_header_bytes(c: Choices, data: bytes) -> bytes:
    return in_envelope(data, "header", lambda header: mutate_bytes(c, header))


def mutate_payload(c: Choices, data: bytes) -> bytes:
    return in_envelope(data, "payload", lambda payload: mutate_bytes(c, payload))


MESSAGE_MUTATIONS = (mutate_bytes, mutate_envelope, mutate_header, mutate_header_bytes, mutate_payload)


def mutate_message(c: Choices, data: bytes) -> bytes:
    return c.pick(MESSAGE_MUTATIONS)(c, data)
