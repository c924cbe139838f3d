"""The BEV tensor codec: what the payload of a ``bev`` message holds (docs/PROTOCOL.md).

Four stages, each optional, always applied in this order on encode (and reversed on decode):

1. sparsify  (Where2comm-style): keep only the cells whose sigmoid(confidence) >= threshold;
   the body starts with a packed bitmask of the kept cells, then the values are (C, K).
2. quantize: fp32, fp16, or int8 with a symmetric per-channel scale (scale = max|x| / 127).
3. delta (dense int8 only): each int8 value replaced by its difference to the one above it,
   then by that difference's difference to the one on its left (as PNG's filters, mod 256): a
   BEV is smooth, so the differences are small numbers the compressor packs far better.
4. compress: none, zstd or lz4 (frame format) over the whole body.

``DEFAULT_CODEC`` is what an RSU sends unless told otherwise: the smallest setting within 1 mAP
of uncompressed features (benchmarks/bench_codec.py).

Decoding handles untrusted bytes: anything malformed raises ``WireError("bad_payload", ...)``
and nothing else, and decompression never produces more than the body size the shape allows.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import lz4.frame
import numpy as np
import zstandard
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.io import first_error

DROPPED_LOGIT = -20.0  # confidence logit given to cells the sender dropped (sigmoid ~ 2e-9)
MAX_ELEMENTS = 1 << 24  # C * H * W a decoder accepts by default (64 MiB as float32)
FP16_MAX = 65504.0
QUANT_ITEMSIZE = {"fp32": 4, "fp16": 2, "int8": 1}
QUANT_DTYPE = {"fp32": np.dtype("<f4"), "fp16": np.dtype("<f2"), "int8": np.dtype("i1")}
LEVELS = {"none": (0, 22), "zstd": (1, 22), "lz4": (0, 16)}


class WireError(Exception):
    """Untrusted bytes that cannot be accepted.

    ``reason`` is a short machine word for counting rejections (not_msgpack, bad_version,
    bad_type, bad_header, too_large, bad_payload); ``message`` is one line for a human.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.message = message


class CodecSpec(BaseModel):
    """How a tensor was encoded; travels in the BEV header as ``codec``.

    Unknown keys are rejected: a stage the decoder does not know would corrupt the tensor.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    quant: Literal["fp32", "fp16", "int8"] = "fp16"
    sparse_threshold: float | None = Field(
        None, ge=0, le=1, description="keep cells with sigmoid(confidence) >= this; None sends all cells"
    )
    confidence_channel: int = Field(
        -1, description="channel holding the confidence logit (negative: from the end)"
    )
    delta: Literal["none", "rows+cols"] = Field(
        "none", description="rows+cols: int8 values as differences to the cell above, then to the left"
    )
    compression: Literal["none", "zstd", "lz4"] = "zstd"
    level: int = Field(3, description="zstd 1..22, lz4 0..16 (>= 3: high compression); ignored for none")

    @model_validator(mode="after")
    def _level_in_range(self) -> CodecSpec:
        lo, hi = LEVELS[self.compression]
        if not lo <= self.level <= hi:
            raise ValueError(f"level {self.level} is outside {lo}..{hi} for compression '{self.compression}'")
        if self.delta != "none" and (self.quant != "int8" or self.sparse_threshold is not None):
            raise ValueError(
                f"delta {self.delta} applies to a dense int8 tensor (quant int8, no sparse_threshold)"
            )
        return self


# int8 with differences along both axes and zstd 6: 1.6x smaller than int8 + zstd 19, at a tenth
# of the encode time, and decoded to exactly the same int8 values
DEFAULT_CODEC = CodecSpec(quant="int8", delta="rows+cols", compression="zstd", level=6)


# ---------------------------------------------------------------------------- stage 1: sparsify


def keep_mask(confidence: np.ndarray, threshold: float) -> np.ndarray:
    """(H, W) confidence logits -> (H, W) bool, sigmoid(logit) >= threshold (in float64)."""
    with np.errstate(over="ignore"):
        prob = 1.0 / (1.0 + np.exp(-np.asarray(confidence, dtype=np.float64)))
    return prob >= threshold


def mask_bytes(n_cells: int) -> int:
    """Bytes of the packed bitmask over n_cells = H * W cells."""
    return (n_cells + 7) // 8


# ---------------------------------------------------------------------------- stage 2: quantize


def quantize(values: np.ndarray, quant: str) -> bytes:
    """(C, N) float32 -> bytes: [C float32 scales if int8] + C * N values, channel-major."""
    if quant == "fp32":
        return values.astype("<f4").tobytes()
    if quant == "fp16":
        return np.clip(values, -FP16_MAX, FP16_MAX).astype("<f2").tobytes()
    peak = np.abs(values).max(axis=1) if values.shape[1] else np.zeros(values.shape[0], np.float32)
    scales = (peak / np.float32(127.0)).astype(np.float32)
    safe = np.where(scales > 0, scales, np.float32(1.0))[:, None]
    q = values / safe  # rounded and clipped in place: the same values, a sixth of the time
    np.rint(q, out=q)
    np.clip(q, -127, 127, out=q)
    return scales.astype("<f4").tobytes() + q.astype(np.int8).tobytes()


def quantized_bytes(quant: str, channels: int, n: int) -> int:
    """Length of quantize()'s output for (channels, n) values."""
    return (4 * channels if quant == "int8" else 0) + channels * n * QUANT_ITEMSIZE[quant]


def dequantize(body: memoryview, quant: str, channels: int, n: int) -> np.ndarray:
    """Inverse of quantize: exactly quantized_bytes() bytes -> (C, N) float32, finite."""
    if quant == "int8":
        scales = np.frombuffer(body, "<f4", channels).astype(np.float32)
        if not np.all(np.isfinite(scales)) or np.any(scales < 0):
            raise WireError("bad_payload", "int8 scales must be finite and >= 0")
        q = np.frombuffer(body, np.int8, channels * n, offset=4 * channels).reshape(channels, n)
        with np.errstate(over="ignore"):
            values = q.astype(np.float32) * scales[:, None]
        if not np.all(np.isfinite(values)):  # a finite scale above FLT_MAX / 127 overflows
            raise WireError("bad_payload", "int8 values overflow float32 (scale too large)")
        return values
    values = np.frombuffer(body, QUANT_DTYPE[quant], channels * n).reshape(channels, n).astype(np.float32)
    if not np.all(np.isfinite(values)):
        raise WireError("bad_payload", f"{quant} values contain NaN or infinity")
    return values


# ---------------------------------------------------------------------------- stage 3: delta


def delta_encode(q: np.ndarray) -> np.ndarray:
    """(C, H, W) int8 -> the same shape: differences to the row above, then to the column on the
    left (the first row and column against 0), wrapping as int8 does."""
    rows = np.diff(q, axis=1, prepend=np.zeros_like(q[:, :1]))
    return np.diff(rows, axis=2, prepend=np.zeros_like(rows[:, :, :1]))


def delta_decode(d: np.ndarray) -> np.ndarray:
    """Inverse of delta_encode (cumulative sums along the columns, then the rows, mod 256)."""
    return np.cumsum(np.cumsum(d, axis=2, dtype=np.int8), axis=1, dtype=np.int8)


# ---------------------------------------------------------------------------- stage 4: compress


def compress(body: bytes, compression: str, level: int) -> bytes:
    if compression == "zstd":
        return zstandard.ZstdCompressor(level=level, write_content_size=True).compress(body)
    if compression == "lz4":
        return lz4.frame.compress(body, compression_level=level, store_size=True)
    return body


def decompress(data: bytes, compression: str, limit: int) -> bytes:
    """Decompress one frame with no trailing bytes, producing at most ``limit`` bytes."""
    if compression == "none":
        return data
    try:
        if compression == "zstd":
            declared = zstandard.get_frame_parameters(data).content_size
            if declared != zstandard.CONTENTSIZE_UNKNOWN and declared > limit:
                raise WireError(
                    "bad_payload", f"zstd frame declares {declared} bytes, at most {limit} allowed"
                )
            return zstandard.ZstdDecompressor().decompress(
                data, max_output_size=limit, allow_extra_data=False
            )
        # the output buffer is allocated at max_length: the size the frame declares, if it does
        bound = lz4.frame.get_frame_info(data)["content_size"] or limit  # 0: the size is not stored
        if bound > limit:
            raise WireError("bad_payload", f"lz4 frame declares {bound} bytes, at most {limit} allowed")
        dec = lz4.frame.LZ4FrameDecompressor()
        out = dec.decompress(data, max_length=bound + 1)
    except WireError:
        raise
    except Exception as exc:  # zstd/lz4 raise assorted types on corrupt frames
        raise WireError("bad_payload", f"corrupt {compression} frame ({exc})") from None
    if len(out) > bound:
        raise WireError("bad_payload", f"lz4 frame decompresses past {bound} bytes")
    if not dec.eof:
        raise WireError("bad_payload", "lz4 frame is truncated")
    if dec.unused_data:
        raise WireError("bad_payload", f"{len(dec.unused_data)} bytes after the lz4 frame")
    return out


# ---------------------------------------------------------------------------- whole tensor


def max_body_bytes(spec: CodecSpec, shape: tuple[int, int, int]) -> int:
    """Largest uncompressed body a tensor of ``shape`` can have under ``spec`` (the bomb guard)."""
    c, h, w = shape
    sparse = mask_bytes(h * w) if spec.sparse_threshold is not None else 0
    return sparse + quantized_bytes(spec.quant, c, h * w)


def encode_tensor(x: np.ndarray, spec: CodecSpec | None = None) -> tuple[bytes, dict]:
    """(C, H, W) float32 -> (payload bytes, spec dict for the header's ``codec``).

    Raises ValueError for a tensor that is not 3-D, has non-finite values, or is too large.
    """
    spec = spec or CodecSpec()
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 3 or min(x.shape) < 1:
        raise ValueError(f"tensor must be (C, H, W) with every size >= 1, got shape {x.shape}")
    if x.size > MAX_ELEMENTS:
        raise ValueError(f"tensor has {x.size} elements, more than the {MAX_ELEMENTS} decoders accept")
    if not np.all(np.isfinite(x)):
        raise ValueError("tensor contains NaN or infinity")
    c, h, w = x.shape
    flat = x.reshape(c, h * w)
    head = b""
    if spec.sparse_threshold is not None:
        if not -c <= spec.confidence_channel < c:
            raise ValueError(f"confidence_channel {spec.confidence_channel} is out of range for {c} channels")
        mask = keep_mask(flat[spec.confidence_channel], spec.sparse_threshold)
        head = np.packbits(mask, bitorder="big").tobytes()
        flat = flat[:, mask]
    body = head + quantize(flat, spec.quant)
    if spec.delta != "none":
        q = np.frombuffer(body, np.int8, c * h * w, offset=4 * c).reshape(c, h, w)
        body = body[: 4 * c] + delta_encode(q).tobytes()
    return compress(body, spec.compression, spec.level), spec.model_dump()


def _check_shape(shape: Sequence[int], max_elements: int) -> tuple[int, int, int]:
    ok = isinstance(shape, list | tuple) and len(shape) == 3
    ok = ok and all(isinstance(s, int | np.integer) and not isinstance(s, bool) and s >= 1 for s in shape)
    if not ok:
        raise WireError("bad_payload", f"shape must be three positive integers (C, H, W), got {shape!r}")
    c, h, w = (int(s) for s in shape)
    if c * h * w > max_elements:
        raise WireError("bad_payload", f"shape {(c, h, w)} has more than {max_elements} elements")
    return c, h, w


def _check_spec(spec: CodecSpec | Mapping) -> CodecSpec:
    if isinstance(spec, CodecSpec):
        return spec
    missing = sorted(set(CodecSpec.model_fields) - set(spec)) if isinstance(spec, Mapping) else []
    if missing:  # a sender states every stage: a default filled in could decode the wrong one
        raise WireError("bad_payload", f"codec field '{missing[0]}': missing (every codec key is required)")
    try:
        return CodecSpec.model_validate(spec, strict=True)
    except ValidationError as exc:
        where, msg, _ = first_error(exc)
        raise WireError("bad_payload", f"codec field '{where}': {msg}") from None


def decode_tensor(
    data: bytes, spec: CodecSpec | Mapping, shape: Sequence[int], max_elements: int = MAX_ELEMENTS
) -> np.ndarray:
    """Payload bytes + the header's codec and shape -> (C, H, W) float32.

    Cells the sender dropped come back as 0 in feature channels and DROPPED_LOGIT in the
    confidence channel. Raises only WireError("bad_payload", ...).
    """
    spec = _check_spec(spec)
    c, h, w = _check_shape(shape, max_elements)
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError("bad_payload", f"payload must be bytes, got {type(data).__name__}")
    body = memoryview(decompress(bytes(data), spec.compression, max_body_bytes(spec, (c, h, w))))
    n_cells = h * w
    offset, mask = 0, None
    if spec.sparse_threshold is not None:
        if not -c <= spec.confidence_channel < c:
            raise WireError(
                "bad_payload", f"confidence_channel {spec.confidence_channel} out of range for {c}"
            )
        offset = mask_bytes(n_cells)
        if len(body) < offset:
            raise WireError(
                "bad_payload", f"body is {len(body)} bytes, shorter than the {offset}-byte bitmask"
            )
        packed = np.frombuffer(body, np.uint8, offset)
        mask = np.unpackbits(packed, count=n_cells, bitorder="big").astype(bool)
        if np.packbits(mask, bitorder="big").tobytes() != packed.tobytes():
            raise WireError("bad_payload", "bitmask padding bits are not zero")
    n = int(mask.sum()) if mask is not None else n_cells
    expected = offset + quantized_bytes(spec.quant, c, n)
    if len(body) != expected:
        raise WireError(
            "bad_payload", f"body is {len(body)} bytes, expected {expected} for {c}x{n} {spec.quant} values"
        )
    if spec.delta != "none":
        d = np.frombuffer(body, np.int8, c * n, offset=offset + 4 * c).reshape(c, h, w)
        body = memoryview(bytes(body[: offset + 4 * c]) + delta_decode(d).tobytes())
    values = dequantize(body[offset:], spec.quant, c, n)
    if mask is None:
        return values.reshape(c, h, w)
    out = np.zeros((c, n_cells), np.float32)
    out[spec.confidence_channel] = DROPPED_LOGIT
    out[:, mask] = values
    return out.reshape(c, h, w)
