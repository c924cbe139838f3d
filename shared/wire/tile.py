"""The payload of a ``tile`` message: the RSU's ground tile as one 8-bit greyscale PNG.

The tile (shared/pipeline/ground_tile.py) is uint8, 0 where no RSU camera sees the cell; PNG keeps
it exactly, so the vehicle's refiner reads what it was fitted on. Decoding handles untrusted
bytes: the PNG's own header must declare the header's grid shape, 8-bit greyscale, before
anything is decompressed (a small file cannot unpack into a huge image), its image data must not
inflate past what that image needs (libpng inflates all of it: 7 MiB of deflated zeros after the
rows cost it 20 s), and anything else raises ``WireError("bad_payload", ...)``.
"""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np

from shared.wire.codec import MAX_ELEMENTS, WireError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
GREYSCALE = 0  # the PNG colour type of a one-channel image
# chunks read to find the image data: 65 536 chunks of a legitimate (<= 8 MiB) tile average 128
# bytes at most, and this bounds the walk over a file of millions of empty ones
MAX_CHUNKS = 1 << 16


def encode_tile(tile: np.ndarray) -> bytes:
    """(H, W) uint8 tile -> PNG bytes (lossless)."""
    tile = np.asarray(tile)
    if tile.ndim != 2 or tile.dtype != np.uint8:
        raise WireError("bad_payload", f"a tile is (H, W) uint8, got {tile.shape} {tile.dtype}")
    ok, png = cv2.imencode(".png", tile, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise WireError("bad_payload", f"PNG encoding of a {tile.shape} tile failed")
    return png.tobytes()


def png_size(payload: bytes) -> tuple[int, int, int, int]:
    """(width, height, bit depth, colour type) from a PNG's IHDR, the chunk it must start with."""
    if len(payload) < 33 or payload[:8] != PNG_SIGNATURE or payload[12:16] != b"IHDR":
        raise WireError("bad_payload", "tile payload is not a PNG (no signature and IHDR chunk)")
    width, height, depth, colour = struct.unpack(">IIBB", payload[16:26])
    return width, height, depth, colour


def image_data(payload: bytes) -> bytes:
    """The data of a PNG's IDAT chunks, joined: the zlib stream of its filtered rows."""
    parts, pos = [], len(PNG_SIGNATURE)
    for _ in range(MAX_CHUNKS):
        if pos + 8 > len(payload):
            return b"".join(parts)
        length, kind = struct.unpack_from(">I4s", payload, pos)
        if kind == b"IEND":
            return b"".join(parts)
        if kind == b"IDAT":
            parts.append(payload[pos + 8 : pos + 8 + length])
        pos += 12 + length
    raise WireError("bad_payload", f"tile PNG has more than {MAX_CHUNKS} chunks")


def check_image_data(payload: bytes, shape: tuple[int, int]) -> None:
    """Inflate the image data, at most one byte past what an (H, W) 8-bit greyscale image holds:
    h * w bytes, a filter byte per row and, interlaced, fewer than h + 7 more (Adam7's passes)."""
    h, w = shape
    limit = h * (w + 2) + 7
    try:
        rows = zlib.decompressobj().decompress(image_data(payload), limit + 1)
    except zlib.error as exc:
        raise WireError("bad_payload", f"tile PNG image data is not a zlib stream ({exc})") from None
    if len(rows) > limit:
        raise WireError("bad_payload", f"tile PNG image data inflates past the {limit} bytes of its size")


def decode_tile(payload: bytes, shape: tuple[int, int]) -> np.ndarray:
    """PNG bytes -> the (H, W) uint8 tile; ``shape`` is what the header's grid says it is."""
    h, w = shape
    if h * w > MAX_ELEMENTS:
        raise WireError("bad_payload", f"tile of {h} x {w} cells exceeds the limit of {MAX_ELEMENTS}")
    width, height, depth, colour = png_size(bytes(payload))
    if (height, width) != (h, w) or depth != 8 or colour != GREYSCALE:
        raise WireError(
            "bad_payload",
            f"tile PNG is {height} x {width}, {depth}-bit colour type {colour}; "
            f"expected {h} x {w} 8-bit greyscale (type {GREYSCALE})",
        )
    check_image_data(bytes(payload), shape)
    tile = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_UNCHANGED)
    if tile is None or tile.shape != (h, w) or tile.dtype != np.uint8:
        raise WireError("bad_payload", "tile PNG is corrupt (it does not decode to its declared size)")
    return tile
