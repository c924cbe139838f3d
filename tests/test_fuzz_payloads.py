"""The payloads' decoders survive anything and reject it as a bad payload, before they allocate.

A bev message's tensor under every codec setting (``decode_tensor``) and a tile's PNG
(``decode_tile``), given random bytes or a valid payload mutated by benchmarks/fuzz_tensors.py's
operators (their choices drawn by hypothesis): an accepted payload must decode to a finite tensor
of its shape or a tile of its grid's size; NaN, a body of the wrong length, a frame that lies
about its size, a bomb, a PNG whose image is not the grid's or inflates past it must each be a
bad_payload, and the lies and bombs must be refused within the memory the shape allows.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Callable
from dataclasses import replace
from functools import cache

import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from benchmarks.bench_fuzz import decode_case, receive
from benchmarks.fuzz_inputs import (
    CAPTURE_US,
    CODECS,
    POSE,
    RSU,
    SHAPE,
    TILE_GRID,
    mutate_bytes,
    seeds,
    unpack,
)
from benchmarks.fuzz_tensors import (
    TensorCase,
    body_of,
    bomb,
    framed,
    lying,
    mutate_tensor,
    planted,
    resized,
    tensor_seed,
)
from shared.geometry import BevGrid
from shared.wire import BevHeader, CodecSpec, GridSpec, WireError, decode_tile, encode_message
from shared.wire.codec import MAX_ELEMENTS, max_body_bytes
from shared.wire.tile import MAX_CHUNKS
from tests.fuzzing import Drawn, peak_bytes

TILE_SHAPE = TILE_GRID.to_grid().shape


def rejection(fn: Callable[[], object]) -> str:
    with pytest.raises(WireError) as info:
        fn()
    return info.value.reason


# ---------------------------------------------------------------------------- any bytes


@given(st.sampled_from(sorted(CODECS)), st.binary(max_size=2048))
def test_random_payloads_are_rejected_by_name(codec: str, data: bytes) -> None:
    assert decode_case(replace(tensor_seed(codec), payload=data)) in {"bad_payload", "accepted"}
    try:
        assert decode_tile(data, TILE_SHAPE).shape == TILE_SHAPE
    except WireError as exc:
        assert exc.reason == "bad_payload"


# ---------------------------------------------------------------------------- the tensor codecs


@given(st.sampled_from(sorted(CODECS)), st.data())
def test_a_mutated_tensor_payload_is_valid_or_a_bad_payload(codec: str, data: st.DataObject) -> None:
    assert decode_case(mutate_tensor(Drawn(data), tensor_seed(codec))) in {"bad_payload", "accepted"}


@given(st.sampled_from(sorted(CODECS)), st.data())
def test_nan_infinity_or_a_negative_scale_in_a_payload_is_a_bad_payload(
    codec: str, data: st.DataObject
) -> None:
    assert decode_case(planted(Drawn(data), tensor_seed(codec))) == "bad_payload"


@given(st.sampled_from(sorted(CODECS)), st.data())
def test_a_body_of_the_wrong_length_is_a_bad_payload(codec: str, data: st.DataObject) -> None:
    assert decode_case(resized(Drawn(data), tensor_seed(codec))) == "bad_payload"


@given(st.sampled_from(sorted(name for name in CODECS if not name.endswith("/none"))), st.data())
def test_a_frame_that_lies_about_its_size_is_a_bad_payload(codec: str, data: st.DataObject) -> None:
    assert decode_case(lying(Drawn(data), tensor_seed(codec))) == "bad_payload"


@given(st.sampled_from(sorted(CODECS)), st.data())
def test_a_bomb_is_refused_within_the_body_the_shape_allows(codec: str, data: st.DataObject) -> None:
    case = bomb(Drawn(data), tensor_seed(codec))
    limit = max_body_bytes(CodecSpec.model_validate(case.codec), SHAPE)
    assert decode_case(case) == "bad_payload"
    # lz4 copies its output once: twice the bound, never the bomb's size
    assert peak_bytes(lambda: decode_case(case)) <= 2 * limit + (64 << 10)


@given(
    st.sampled_from(sorted(CODECS)),
    st.lists(st.integers(1, 2**32), min_size=3, max_size=3).filter(lambda s: math.prod(s) > MAX_ELEMENTS),
)
def test_a_huge_shape_is_refused_before_anything_is_allocated(codec: str, shape: list[int]) -> None:
    case = replace(tensor_seed(codec), shape=shape)
    assert decode_case(case) == "bad_payload"
    assert peak_bytes(lambda: decode_case(case)) < 64 << 10


def test_a_bev_header_claiming_a_huge_grid_with_a_tiny_payload_is_refused_before_it_allocates() -> None:
    grid = BevGrid(5e3, 5e3, 5e3, 5e3, 1.0)  # 10 000 x 10 000 cells: 10^8 elements a channel
    header = BevHeader(
        rsu_id=RSU,
        seq=1,
        capture_ts_us=CAPTURE_US,
        send_ts_us=CAPTURE_US,
        grid=GridSpec.of(grid),
        world_from_grid=POSE,
        codec=CODECS["fp16/zstd"],
        shape=[1, *grid.shape],
    )
    data = encode_message("bev", header, framed(bytes(1000), "zstd", None))
    assert receive(data) == "bad_payload"
    assert peak_bytes(lambda: receive(data)) < 1 << 20


def test_an_lz4_frame_declaring_more_than_the_shape_allows_is_refused_before_it_allocates() -> None:
    spec = CODECS["fp32/lz4"]
    shape = (1, 4096, 4096)  # 64 MiB at most; the frame says 100 MiB, and holds 1 KB
    body, _ = body_of(tensor_seed("fp32/lz4"))
    for declared in (max_body_bytes(spec, shape) + 1, 100 << 20):
        case = TensorCase(framed(body, "lz4", declared), spec.model_dump(), list(shape))
        assert decode_case(case) == "bad_payload"
        assert peak_bytes(lambda c=case: decode_case(c)) < 1 << 20


# ---------------------------------------------------------------------------- the PNG tile


def chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png(width: int, height: int, image_data: bytes, before_idat: bytes = b"") -> bytes:
    """An 8-bit greyscale PNG whose IHDR says ``width`` x ``height``, CRCs right."""
    ihdr = chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
    return b"\x89PNG\r\n\x1a\n" + ihdr + before_idat + chunk(b"IDAT", image_data) + chunk(b"IEND", b"")


ROWS = b"".join(b"\x00" + bytes(TILE_SHAPE[1]) for _ in range(TILE_SHAPE[0]))  # filter 0, all unseen


@cache
def zeros_after_the_rows(extra: int) -> bytes:
    z = zlib.compressobj(9)
    return z.compress(ROWS) + z.compress(bytes(extra)) + z.flush()


@given(st.data())
def test_a_mutated_png_is_a_bad_payload_or_a_tile_of_its_size(data: st.DataObject) -> None:
    payload = unpack(seeds()["tile"][0])["payload"]
    try:
        assert decode_tile(mutate_bytes(Drawn(data), payload), TILE_SHAPE).shape == TILE_SHAPE
    except WireError as exc:
        assert exc.reason == "bad_payload"


@given(st.integers(1, 2**31 - 1), st.integers(1, 2**31 - 1), st.booleans())
def test_a_png_that_lies_about_its_size_is_refused_before_it_is_inflated(
    width: int, height: int, grid_agrees: bool
) -> None:
    """An IHDR of another size than the header's grid, or of the grid's when the grid is past the
    limit (10000 x 10000), is refused before anything is inflated; one that agrees with a grid
    within the limit but holds 16 x 16 rows does not decode to it."""
    assume((height, width) != TILE_SHAPE)
    lie = png(width, height, zlib.compress(ROWS))
    shape = (height, width) if grid_agrees else TILE_SHAPE
    assert rejection(lambda: decode_tile(lie, shape)) == "bad_payload"
    if not grid_agrees or height * width > MAX_ELEMENTS:
        assert peak_bytes(lambda: decode_tile(lie, shape)) < 64 << 10


def test_a_png_of_ten_thousand_squared_is_refused_before_it_is_inflated() -> None:
    lie = png(10_000, 10_000, zlib.compress(bytes(10_001)))
    assert rejection(lambda: decode_tile(lie, (10_000, 10_000))) == "bad_payload"
    assert peak_bytes(lambda: decode_tile(lie, (10_000, 10_000))) < 64 << 10


@given(st.sampled_from([TILE_SHAPE[0] + 8, 1 << 20, 64 << 20]))  # the first: one byte past the bound
def test_image_data_inflating_past_the_image_is_refused_within_its_size(extra: int) -> None:
    """libpng inflates all of it: 7 MiB of deflated zeros after the rows took it 20 s."""
    payload = png(TILE_SHAPE[1], TILE_SHAPE[0], zeros_after_the_rows(extra))
    assert rejection(lambda: decode_tile(payload, TILE_SHAPE)) == "bad_payload"
    assert peak_bytes(lambda: decode_tile(payload, TILE_SHAPE)) < 1 << 20  # the 64 MiB case too


def test_a_png_of_a_million_chunks_is_refused_after_a_bounded_walk() -> None:
    many = png(
        TILE_SHAPE[1], TILE_SHAPE[0], zlib.compress(ROWS), before_idat=chunk(b"tEXt", b"") * (MAX_CHUNKS + 1)
    )
    assert rejection(lambda: decode_tile(many, TILE_SHAPE)) == "bad_payload"
    fine = png(TILE_SHAPE[1], TILE_SHAPE[0], zlib.compress(ROWS), before_idat=chunk(b"tEXt", b"a\0b") * 100)
    assert decode_tile(fine, TILE_SHAPE).shape == TILE_SHAPE
