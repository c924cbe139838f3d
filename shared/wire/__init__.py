"""The V2I wire format (docs/PROTOCOL.md): message envelopes and the BEV tensor codec.

    data = encode_message("bev", BevHeader(..., codec=spec, shape=[C, H, W]), payload)
    msg = decode_message(data)                       # raises only WireError
    bev = decode_tensor(msg.payload, msg.header.codec, msg.header.shape)

Pure bytes in, bytes out: no Zenoh here. Key expressions, sessions, queryables and liveliness
are in ``shared.transport``.
"""

from shared.wire.codec import DEFAULT_CODEC, DROPPED_LOGIT, CodecSpec, WireError, decode_tensor, encode_tensor
from shared.wire.messages import (
    KINDS,
    MAX_MESSAGE_SIZE,
    VERSION,
    Auth,
    BevHeader,
    CameraSpec,
    Decoded,
    Envelope,
    GridSpec,
    HeartbeatHeader,
    MetaHeader,
    PoseSpec,
    TileHeader,
    decode_message,
    encode_header,
    encode_message,
    open_envelope,
    read_header,
)
from shared.wire.tile import decode_tile, encode_tile

__all__ = [
    "DROPPED_LOGIT",
    "KINDS",
    "MAX_MESSAGE_SIZE",
    "VERSION",
    "Auth",
    "BevHeader",
    "CameraSpec",
    "CodecSpec",
    "DEFAULT_CODEC",
    "Decoded",
    "Envelope",
    "GridSpec",
    "HeartbeatHeader",
    "MetaHeader",
    "PoseSpec",
    "TileHeader",
    "WireError",
    "decode_message",
    "decode_tensor",
    "decode_tile",
    "encode_header",
    "encode_message",
    "encode_tensor",
    "encode_tile",
    "open_envelope",
    "read_header",
]
