"""The tensor payloads ``decode_tensor`` is fuzzed with, and the mutations only a codec-aware
fuzzer makes of them (benchmarks/fuzz_inputs.py mutates whole messages): the payload's bytes, or
the codec or shape it is read with, made wrong; a non-finite value or a negative scale planted in
a well-formed body; a body of the wrong size; a frame that declares a size it does not hold; a
decompression bomb. Shared by benchmarks/bench_fuzz.py and tests/test_fuzz_payloads.py.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import lz4.frame
import numpy as np
import zstandard

from benchmarks.fuzz_inputs import CODECS, INF, NAN, SHAPE, Choices, edit, features, mutate_bytes
from shared.wire import CodecSpec, encode_tensor
from shared.wire.codec import QUANT_ITEMSIZE, compress, decompress, mask_bytes, max_body_bytes

ZSTD_MAGIC = (0xFD2FB528).to_bytes(4, "little")


@dataclass(frozen=True)
class TensorCase:
    """What ``decode_tensor`` reads: a bev message's payload and its header's codec and shape."""

    payload: bytes
    codec: object
    shape: object


@functools.cache
def tensor_seed(name: str) -> TensorCase:
    payload, codec = encode_tensor(features(), CODECS[name])
    return TensorCase(payload, codec, list(SHAPE))



def zstd_header(declared: int) -> bytes:
    """A zstd frame header (RFC 8878 3.1.1.1) with an 8-byte content size and a 1 MiB window."""
    return ZSTD_MAGIC + bytes([0xC0, 10 << 3]) + declared.to_bytes(8, "little")


def framed(body: bytes, compression: str, declared: int | None) -> bytes:
    """``body`` as one frame of ``compression`` whose header says it holds ``declared`` bytes
    (None: no size in the header); a size other than len(body) is a lie."""
    if compression == "zstd":
        frame = zstandard.ZstdCompressor(write_content_size=declared is not None).compress(body)
        if declared is None or declared == len(body):
            return frame
        return zstd_header(declared) + frame[zstandard.frame_header_size(frame) :]
    if compression == "lz4":
        frame = lz4.frame.compress(body, block_linked=False, store_size=declared is not None)
        if declared is None or declared == len(body):
            return frame
        header = lz4.frame.LZ4FrameCompressor(block_linked=False).begin(source_size=declared)
        return header + frame[len(header) :]
    return body


def body_of(case: TensorCase) -> tuple[bytes, CodecSpec]:
    """A valid case's uncompressed body and its codec."""
    spec = CodecSpec.model_validate(case.codec)
    return decompress(case.payload, spec.compression, max_body_bytes(spec, SHAPE)), spec


def recompressed(case: TensorCase, body: bytes) -> TensorCase:
    spec = CodecSpec.model_validate(case.codec)
    return replace(case, payload=compress(body, spec.compression, spec.level))


def planted(c: Choices, case: TensorCase) -> TensorCase:
    """What the format forbids in a well-formed frame: a non-finite value in a value slot (fp32,
    fp16), or a non-finite or negative scale (int8)."""
    body, spec = body_of(case)
    start = mask_bytes(SHAPE[1] * SHAPE[2]) if spec.sparse_threshold is not None else 0
    if spec.quant == "int8":
        offset, value = start + 4 * c.integer(0, SHAPE[0] - 1), np.float32(c.pick((NAN, INF, -INF, -1.0)))
    else:
        slots = (len(body) - start) // QUANT_ITEMSIZE[spec.quant]
        offset = start + QUANT_ITEMSIZE[spec.quant] * c.integer(0, slots - 1)
        value = np.array(c.pick((NAN, INF, -INF)), "<f4" if spec.quant == "fp32" else "<f2")
    raw = value.tobytes()
    return recompressed(case, body[:offset] + raw + body[offset + len(raw) :])


def resized(c: Choices, case: TensorCase) -> TensorCase:
    """A well-formed frame around a body some bytes too short or too long."""
    body, _ = body_of(case)
    cut = c.integer(1, len(body))
    return recompressed(case, body[:-cut] if c.integer(0, 1) else body + bytes(cut))


def lying(c: Choices, case: TensorCase) -> TensorCase:
    """The right body in a frame that declares another size."""
    body, spec = body_of(case)
    declared = c.pick((0, 1, len(body) - 1, len(body) + 1, 2 * len(body), 2**40))
    return replace(case, payload=framed(body, spec.compression, declared))


def bomb(c: Choices, case: TensorCase) -> TensorCase:
    """Zeros far past the largest body the shape allows, a few KB compressed, the size declared or
    not."""
    _, spec = body_of(case)
    size = max_body_bytes(spec, SHAPE) * c.pick((2, 64, 4096))
    return replace(case, payload=framed(bytes(size), spec.compression, c.pick((size, None))))


def mutate_tensor(c: Choices, case: TensorCase) -> TensorCase:
    part = c.integer(0, 6)
    if part == 0:
        return replace(case, payload=mutate_bytes(c, case.payload))
    if part == 1:
        return replace(case, codec=edit(c, case.codec))
    if part == 2:
        return replace(case, shape=edit(c, case.shape))
    return (planted, resized, lying, bomb)[part - 3](c, case)
