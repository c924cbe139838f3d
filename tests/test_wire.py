"""The wire format: codec round trips and sizes, message envelopes, and hostile input."""

from __future__ import annotations

import itertools
import time

import lz4.frame
import msgpack
import numpy as np
import pytest
import zstandard

from shared.geometry import BevGrid, Pose
from shared.wire import (
    DEFAULT_CODEC,
    DROPPED_LOGIT,
    Auth,
    BevHeader,
    CameraSpec,
    CodecSpec,
    GridSpec,
    HeartbeatHeader,
    MetaHeader,
    PoseSpec,
    WireError,
    decode_message,
    decode_tensor,
    encode_message,
    encode_tensor,
)
from shared.wire.codec import delta_decode, delta_encode, keep_mask
from shared.wire.signing import Signer, generate_key, signed_bytes, verify

REASONS = {"not_msgpack", "bad_version", "bad_type", "bad_header", "too_large", "bad_payload"}
GRID = BevGrid(45.0, 45.0, 45.0, 45.0, 1.5)  # (60, 60) cells
SHAPE = (17, 60, 60)
QUANTS = ("fp32", "fp16", "int8")
COMPRESSIONS = (("none", 3), ("zstd", 3), ("lz4", 0), ("lz4", 9))


def smooth_features(seed: int = 0, shape: tuple[int, int, int] = SHAPE, keep: float = 0.10) -> np.ndarray:
    """(C, H, W) float32: low-pass random fields (unit std); the last channel is a confidence
    logit that is >= 0 (sigmoid >= 0.5) on ``keep`` of the cells."""
    c, h, w = shape
    noise = np.random.default_rng(seed).standard_normal(shape)
    ky, kx = np.fft.fftfreq(h)[:, None], np.fft.fftfreq(w)[None, :]
    lowpass = np.exp(-(kx**2 + ky**2) * (2 * np.pi * 3.0) ** 2 / 2)
    x = np.real(np.fft.ifft2(np.fft.fft2(noise) * lowpass))
    x /= x.std(axis=(1, 2), keepdims=True)
    conf = 3.0 * x[-1]
    x[-1] = conf - np.quantile(conf, 1 - keep)
    return x.astype(np.float32)


def bev_header(
    spec: dict | CodecSpec, shape: tuple[int, int, int] = SHAPE, grid: BevGrid = GRID
) -> BevHeader:
    return BevHeader(
        rsu_id="rsu-int000",
        seq=41,
        capture_ts_us=1_700_000_000_000_000,
        send_ts_us=1_700_000_000_012_345,
        grid=GridSpec.of(grid),
        world_from_grid=PoseSpec.of(Pose.planar(12.5, -3.0, 0.3)),
        codec=spec,
        shape=list(shape),
    )


def bev_message(spec: CodecSpec | None = None, x: np.ndarray | None = None) -> bytes:
    x = smooth_features() if x is None else x
    payload, spec_dict = encode_tensor(x, spec or CodecSpec())
    return encode_message("bev", bev_header(spec_dict, x.shape), payload)


def envelope(**changes: object) -> bytes:
    """A valid BEV envelope re-packed with some keys changed (None: removed)."""
    env = msgpack.unpackb(bev_message(), raw=False)
    for key, value in changes.items():
        if value is None:
            env.pop(key)
        else:
            env[key] = value
    return msgpack.packb(env, use_bin_type=True)


def reason_of(fn, *args) -> str:
    with pytest.raises(WireError) as info:
        fn(*args)
    assert "\n" not in str(info.value)
    return info.value.reason


# ---------------------------------------------------------------------------- codec round trips


@pytest.mark.parametrize("quant", QUANTS)
@pytest.mark.parametrize("compression,level", COMPRESSIONS)
@pytest.mark.parametrize("threshold", [None, 0.5])
def test_round_trip(quant: str, compression: str, level: int, threshold: float | None) -> None:
    x = smooth_features()
    spec = CodecSpec(quant=quant, sparse_threshold=threshold, compression=compression, level=level)
    data, spec_dict = encode_tensor(x, spec)
    y = decode_tensor(data, spec_dict, x.shape)
    assert y.shape == x.shape and y.dtype == np.float32
    kept = np.ones(x.shape[1:], bool) if threshold is None else keep_mask(x[-1], threshold)
    ref = x[:, kept]
    got = y[:, kept]
    if quant == "fp32":
        np.testing.assert_array_equal(got, ref)
    elif quant == "fp16":
        assert np.all(np.abs(got - ref) <= 1e-3 * np.abs(ref) + 1e-7)
    else:
        scale = np.abs(ref).max(axis=1) / 127
        assert np.all(np.abs(got - ref) <= scale[:, None] / 2 * (1 + 1e-5))
    if threshold is not None:
        assert np.all(y[:-1, ~kept] == 0) and np.all(y[-1, ~kept] == DROPPED_LOGIT)


def test_sparsification_keeps_exactly_the_confident_cells() -> None:
    x = smooth_features(seed=3)
    for threshold in (0.0, 0.3, 0.5, 0.9, 1.0):
        data, spec = encode_tensor(x, CodecSpec(quant="fp32", sparse_threshold=threshold, compression="none"))
        y = decode_tensor(data, spec, x.shape)
        expected = 1.0 / (1.0 + np.exp(-x[-1].astype(np.float64))) >= threshold
        received = y[-1] != DROPPED_LOGIT
        np.testing.assert_array_equal(received, expected)
        np.testing.assert_array_equal(y[:, expected], x[:, expected])
        assert np.all(y[:-1, ~expected] == 0)


def test_confidence_channel_option() -> None:
    x = smooth_features()[::-1].copy()  # confidence first
    spec = CodecSpec(quant="fp32", sparse_threshold=0.5, confidence_channel=0, compression="none")
    data, spec_dict = encode_tensor(x, spec)
    y = decode_tensor(data, spec_dict, x.shape)
    kept = x[0] >= 0
    np.testing.assert_array_equal(y[0] != DROPPED_LOGIT, kept)
    assert np.all(y[1:, ~kept] == 0)


def test_edge_tensors() -> None:
    zeros = np.zeros((2, 3, 5), np.float32)  # int8 with scale 0, and a 15-cell bitmask with padding
    for spec in (CodecSpec(quant="int8"), CodecSpec(quant="int8", sparse_threshold=0.5)):
        data, spec_dict = encode_tensor(zeros, spec)
        y = decode_tensor(data, spec_dict, zeros.shape)
        assert np.all(y[0] == 0)
    nothing_kept = np.full((3, 4, 4), -50.0, np.float32)
    data, spec_dict = encode_tensor(nothing_kept, CodecSpec(quant="int8", sparse_threshold=0.5))
    assert np.all(decode_tensor(data, spec_dict, (3, 4, 4))[-1] == DROPPED_LOGIT)
    big = np.full((1, 2, 2), 1e6, np.float32)
    data, spec_dict = encode_tensor(big, CodecSpec(quant="fp16"))
    assert np.all(decode_tensor(data, spec_dict, (1, 2, 2)) == 65504.0)  # clipped, not inf


def test_encode_rejects_bad_tensors() -> None:
    for bad in (np.zeros((4, 4), np.float32), np.zeros((0, 4, 4), np.float32), np.full((1, 2, 2), np.nan)):
        with pytest.raises(ValueError):
            encode_tensor(bad)
    with pytest.raises(ValueError):
        encode_tensor(np.zeros((2, 2, 2)), CodecSpec(sparse_threshold=0.5, confidence_channel=5))
    with pytest.raises(ValueError):
        CodecSpec(compression="zstd", level=40)


# ---------------------------------------------------------------------------- sizes


def _size(x: np.ndarray, **spec: object) -> int:
    return len(encode_tensor(x, CodecSpec(**spec))[0])


def test_sizes_shrink_as_expected() -> None:
    x = smooth_features()
    c, h, w = x.shape
    fp32 = _size(x, quant="fp32", compression="none")
    assert fp32 == x.nbytes == c * h * w * 4
    assert _size(x, quant="fp16", compression="none") * 2 == fp32
    assert _size(x, quant="int8", compression="none") == c * h * w + 4 * c
    sparse = _size(x, quant="fp32", sparse_threshold=0.5, compression="none")  # keeps 10% of cells
    assert sparse == (h * w + 7) // 8 + c * round(0.1 * h * w) * 4
    assert sparse < 0.2 * fp32
    assert _size(x, quant="fp16", compression="zstd") < _size(x, quant="fp16", compression="none")


def test_wire_bytes_are_the_encoded_bytes() -> None:
    x = smooth_features()
    payload, spec = encode_tensor(x, CodecSpec(quant="fp16", compression="zstd"))
    data = encode_message("bev", bev_header(spec), payload)
    assert decode_message(data).payload == payload
    assert len(data) - len(payload) < 512  # envelope + header overhead


# ---------------------------------------------------------------------------- messages


def test_every_kind_round_trips() -> None:
    x = smooth_features()
    data = bev_message(CodecSpec(quant="int8", sparse_threshold=0.5), x)
    msg = decode_message(data)
    assert msg.type == "bev" and isinstance(msg.header, BevHeader) and msg.auth == Auth()
    assert msg.header.world_from_grid.to_pose().yaw == pytest.approx(0.3)
    y = decode_tensor(msg.payload, msg.header.codec, msg.header.shape)
    assert y.shape == x.shape

    meta = MetaHeader(
        rsu_id="rsu-int000",
        region="town01",
        grid=GridSpec.of(GRID),
        world_from_grid=PoseSpec.of(Pose.identity()),
        cameras=[
            CameraSpec(
                name="north",
                width=1920,
                height=1080,
                intrinsics=[[1000.0, 0, 960], [0, 1000.0, 540], [0, 0, 1]],
                camera_from_world=PoseSpec.of(Pose.from_xyz_ypr(1, 2, 7, 0.5, 0.4)),
            )
        ],
        model_id="v2i-hd-tiny@ckpt-0012",
        codec=CodecSpec(),
        rate_hz=10.0,
    )
    beat = HeartbeatHeader(rsu_id="rsu-int000", seq=7, ts_us=1, status="ok", stats={"sent": 3, "fps": 9.8})
    for kind, header in (("meta", meta), ("heartbeat", beat)):
        msg = decode_message(encode_message(kind, header))
        assert msg.type == kind and msg.header == header and msg.payload == b""


def test_encode_message_errors() -> None:
    beat = HeartbeatHeader(rsu_id="r1", seq=1, ts_us=2, status="ok")
    assert reason_of(encode_message, "bev", beat) == "bad_type"
    assert reason_of(encode_message, "heartbeat", beat, b"x") == "bad_payload"
    assert reason_of(encode_message, "bev", bev_header(CodecSpec()), b"x" * 100, None, 50) == "too_large"


# ---------------------------------------------------------------------------- hostile input


def test_malformed_envelopes() -> None:
    good = bev_message()
    header = msgpack.unpackb(msgpack.unpackb(good, raw=False)["header"], raw=False)
    no_seq = msgpack.packb({k: v for k, v in header.items() if k != "seq"}, use_bin_type=True)
    wrong_shape = msgpack.packb({**header, "shape": [17, 60, 61]}, use_bin_type=True)
    nan_grid = msgpack.packb({**header, "grid": {**header["grid"], "front": float("nan")}}, use_bin_type=True)
    channels = header["shape"][0]
    confidence = [
        msgpack.packb({**header, "codec": {**header["codec"], "confidence_channel": c}}, use_bin_type=True)
        for c in (channels, -channels - 1)  # out of range for a dense message too
    ]
    times = [
        msgpack.packb({**header, field: value}, use_bin_type=True)
        for field in ("capture_ts_us", "send_ts_us")
        for value in (-1, 4_102_444_800_000_001)  # before 1970, after 2100
    ]
    cases = {
        "not_msgpack": [
            good[:-1],
            good[:5],
            b"",
            b"\xc1",
            np.random.default_rng(1).bytes(64),
            msgpack.packb([1]),
        ],
        "bad_version": [envelope(v=1), envelope(v=None), envelope(v="2"), envelope(v=True), envelope(v=2.0)],
        "bad_type": [envelope(type="video"), envelope(type=None), envelope(type=b"bev")],
        "bad_header": [
            envelope(header=no_seq),
            envelope(header=wrong_shape),
            envelope(header=nan_grid),
            *(envelope(header=h) for h in confidence + times),
            envelope(header=b"\xc1junk"),
            envelope(header=msgpack.packb([1, 2])),
            envelope(header="not bytes"),
            envelope(auth={"key_id": b"k" * 8, "sig": None}),
            envelope(auth={"key_id": "k" * 8, "sig": b"s" * 64}),  # key id as a string
            envelope(auth={"key_id": b"k" * 8, "sig": b"s" * 63}),  # signatures are 64 bytes
            envelope(auth={"key_id": b"k" * 7, "sig": b"s" * 64}),
            envelope(auth=None),
        ],
        # the envelope is checked before the header is read: a bev header and payload as a heartbeat
        "bad_payload": [envelope(payload="text"), envelope(payload=None), envelope(type="heartbeat")],
        "too_large": [b"\x00" * (8 * 1024 * 1024 + 1)],
    }
    for reason, inputs in cases.items():
        for data in inputs:
            assert reason_of(decode_message, data) == reason, data[:40]
    assert reason_of(decode_message, good, 100) == "too_large"
    assert reason_of(decode_message, "a string") == "not_msgpack"


def test_unknown_header_keys_are_ignored_even_inside_the_grid() -> None:
    """v1's additive-change rule: a newer sender's extra keys decode (the grid schema is the
    config's, which forbids them, so this pins the wire's own reading of it)."""
    header = msgpack.unpackb(msgpack.unpackb(bev_message(), raw=False)["header"], raw=False)
    newer = {**header, "future": 1, "grid": {**header["grid"], "future": 2}}
    msg = decode_message(envelope(header=msgpack.packb(newer, use_bin_type=True)))
    assert msg.header.grid.to_grid() == decode_message(bev_message()).header.grid.to_grid()


def test_malformed_payloads() -> None:
    x = smooth_features()
    for threshold, quant in itertools.product((None, 0.5), QUANTS):
        spec = CodecSpec(quant=quant, sparse_threshold=threshold, compression="none")
        data, spec_dict = encode_tensor(x, spec)
        for bad in (data[:-1], data + b"\x00", b"", data[:10]):
            assert reason_of(decode_tensor, bad, spec_dict, x.shape) == "bad_payload"
        assert reason_of(decode_tensor, data, spec_dict, (17, 60, 59)) == "bad_payload"
    dense, spec_dict = encode_tensor(x, CodecSpec(quant="fp32", compression="none"))
    nan = np.full(x.size, np.nan, "<f4").tobytes()
    assert reason_of(decode_tensor, nan, spec_dict, x.shape) == "bad_payload"
    sparse_spec = CodecSpec(quant="fp32", sparse_threshold=0.5, compression="none")
    padding_set = b"\xff\xff" + b"\0" * 60  # 15 cells, 15 kept: but bit 16 is padding and must be 0
    assert reason_of(decode_tensor, padding_set, sparse_spec, (1, 3, 5)) == "bad_payload"
    int8_spec = CodecSpec(quant="int8", compression="none")
    assert (
        reason_of(decode_tensor, np.float32([-1]).tobytes() + b"\0" * 4, int8_spec, (1, 2, 2))
        == "bad_payload"
    )
    # finite scales whose product overflows float32: the decoded values must still be finite
    huge = np.float32([3e38]).tobytes() + np.int8([127, -127, 1, 0]).tobytes()
    with pytest.raises(WireError, match="overflow") as caught:
        decode_tensor(huge, int8_spec, (1, 2, 2))
    assert caught.value.reason == "bad_payload"
    # a sender's field name is untrusted: the error stays one short line
    crafted = {"quant": "fp32", "evil\nINJECTED " + "x" * 5000: 1}
    with pytest.raises(WireError) as caught:
        decode_tensor(dense, crafted, x.shape)
    assert "\n" not in caught.value.message and len(caught.value.message) < 300
    full = CodecSpec().model_dump()
    for spec in (
        {**full, "quant": "fp8"},
        {**full, "extra": 1},
        {**full, "compression": "zstd", "level": 99},
        [1],
    ):
        assert reason_of(decode_tensor, dense, spec, x.shape) == "bad_payload"
    for shape in ((17, 60), (0, 60, 60), (17.0, 60, 60), (True, 60, 60), (4096, 4096, 4096), "abc"):
        assert reason_of(decode_tensor, dense, spec_dict, shape) == "bad_payload"
    assert reason_of(decode_tensor, "text", spec_dict, x.shape) == "bad_payload"


def test_deltas_are_lossless_and_make_smooth_features_smaller() -> None:
    rng = np.random.default_rng(0)
    q = rng.integers(-128, 128, size=(3, 5, 7), dtype=np.int8)  # every value, wrapping included
    np.testing.assert_array_equal(delta_decode(delta_encode(q)), q)
    d = delta_encode(np.full((1, 2, 3), 5, np.int8))
    np.testing.assert_array_equal(d, [[[5, 0, 0], [0, 0, 0]]])  # a flat field: one value, then zeros
    x = smooth_features()
    plain, _ = encode_tensor(x, CodecSpec(quant="int8", compression="zstd", level=6))
    data, spec = encode_tensor(x, DEFAULT_CODEC)
    assert spec["delta"] == "rows+cols" and len(data) < 0.9 * len(plain)
    int8 = CodecSpec(quant="int8", compression="none")  # the same int8 values, decoded exactly
    np.testing.assert_array_equal(
        decode_tensor(data, spec, x.shape), decode_tensor(*encode_tensor(x, int8), x.shape)
    )
    with pytest.raises(ValueError, match="delta rows\\+cols applies to a dense int8 tensor"):
        CodecSpec(quant="fp16", delta="rows+cols")
    with pytest.raises(ValueError, match="dense int8"):
        CodecSpec(quant="int8", sparse_threshold=0.5, delta="rows+cols")
    # a header that leaves a stage out is refused, not filled in with a default
    partial = {k: v for k, v in spec.items() if k != "delta"}
    with pytest.raises(WireError, match="codec field 'delta': missing") as caught:
        decode_tensor(data, partial, x.shape)
    assert caught.value.reason == "bad_payload"
    assert reason_of(decode_tensor, data, {}, x.shape) == "bad_payload"


def test_corrupt_and_bomb_frames() -> None:
    x = smooth_features()
    shape = x.shape
    for compression in ("zstd", "lz4"):
        spec = CodecSpec(quant="fp16", compression=compression, level=3)
        data, _ = encode_tensor(x, spec)
        for bad in (data[:-1], data[: len(data) // 2], data + b"junk", b"\x00" * 64, b""):
            assert reason_of(decode_tensor, bad, spec, shape) == "bad_payload", compression
    huge = b"\x00" * (32 * 1024 * 1024)  # 32 MiB of zeros, ~1 KiB compressed; the shape allows 122 KB
    bombs = {
        "zstd": [
            zstandard.ZstdCompressor(level=1).compress(huge),
            zstandard.ZstdCompressor(level=1, write_content_size=False).compress(huge),
        ],
        "lz4": [lz4.frame.compress(huge), lz4.frame.compress(huge, store_size=False)],
    }
    for compression, frames in bombs.items():
        for frame in frames:
            assert len(frame) < 400_000
            start = time.perf_counter()
            assert reason_of(
                decode_tensor, frame, CodecSpec(quant="fp16", compression=compression), shape
            ) == ("bad_payload")
            assert time.perf_counter() - start < 0.5
    # a wrong-length body inside a valid frame
    short = zstandard.ZstdCompressor().compress(b"\x00" * 1000)
    assert reason_of(decode_tensor, short, CodecSpec(quant="fp16"), shape) == "bad_payload"


def test_fuzz_never_raises_anything_but_wire_error() -> None:
    rng = np.random.default_rng(1234)
    valid = [
        bev_message(CodecSpec(quant="fp16", compression="zstd")),
        bev_message(CodecSpec(quant="int8", sparse_threshold=0.5, compression="lz4")),
        bev_message(
            CodecSpec(quant="fp32", sparse_threshold=0.5, compression="none"),
            smooth_features(shape=(3, 60, 60)),
        ),
        encode_message(
            "heartbeat", HeartbeatHeader(rsu_id="r", seq=1, ts_us=1, status="ok", stats={"a": 1.5})
        ),
    ]

    def attempt(data: bytes) -> None:
        try:
            msg = decode_message(data)
            if msg.type == "bev":
                decode_tensor(msg.payload, msg.header.codec, msg.header.shape)
        except WireError as exc:
            assert exc.reason in REASONS

    deadline = time.perf_counter() + 2.0
    count = 0
    while time.perf_counter() < deadline and count < 20_000:
        base = valid[count % len(valid)]
        mode = count % 3
        if mode == 0:
            data = rng.bytes(int(rng.integers(0, 300)))
        elif mode == 1:
            data = base[: int(rng.integers(0, len(base)))]
        else:
            buf = bytearray(base)
            for pos in rng.integers(0, len(buf), size=int(rng.integers(1, 8))):
                buf[pos] = int(rng.integers(0, 256))
            data = bytes(buf)
        attempt(data)
        count += 1
    assert count > 300


def test_signed_envelope_carries_a_signature_over_what_was_sent() -> None:
    signer = Signer(generate_key())
    payload, spec_dict = encode_tensor(smooth_features(), CodecSpec())
    header = bev_header(spec_dict, smooth_features().shape)
    msg = decode_message(encode_message("bev", header, payload, signer=signer))
    assert msg.auth.key_id == signer.key_id and len(msg.auth.sig) == 64
    assert msg.signed() == signed_bytes(2, "bev", msg.header_bytes, msg.payload)
    assert verify(signer.private_key.public_key(), msg.signed(), msg.auth.sig)
    unsigned = decode_message(encode_message("bev", header, payload))
    assert unsigned.auth == Auth() and unsigned.signed() == msg.signed()
