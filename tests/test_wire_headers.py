"""The header bytes a signature covers, and the sizes docs/PROTOCOL.md quotes."""

from __future__ import annotations

import msgpack

from shared.wire import CodecSpec, HeartbeatHeader, decode_message, encode_message, encode_tensor
from shared.wire.messages import encode_header
from tests.test_wire import bev_header, smooth_features


def test_header_bytes_are_stable() -> None:
    header = bev_header(CodecSpec(quant="fp16"))
    assert encode_header(header) == encode_header(bev_header(CodecSpec(quant="fp16")))
    data = encode_message("bev", header, b"\x00")
    msg = decode_message(data)
    assert msg.header_bytes == encode_header(header) == encode_header(msg.header)
    assert msgpack.unpackb(data, raw=False)["header"] == msg.header_bytes
    beat = HeartbeatHeader(rsu_id="r1", seq=1, ts_us=2, status="ok", stats={"n": 3})
    # Frozen: changing this breaks every signature made over v1 headers.
    golden = "85a67273755f6964a27231a373657101a574735f757302a6737461747573a26f6ba5737461747381a16e03"
    assert encode_header(beat).hex() == golden


def test_the_protocols_worked_example_sizes() -> None:
    """docs/PROTOCOL.md section 8 quotes these bytes; a header field added or renamed moves them.
    (The zstd payload sizes it quotes depend on the zstd build, so only the framing is held.)"""
    x = smooth_features(seed=0)
    for threshold, header_bytes, body_bytes, framing in ((None, 414, 122_400, 55), (0.5, 422, 12_690, 53)):
        body, _ = encode_tensor(x, CodecSpec(quant="fp16", compression="none", sparse_threshold=threshold))
        data, spec = encode_tensor(
            x, CodecSpec(quant="fp16", compression="zstd", level=3, sparse_threshold=threshold)
        )
        header = bev_header(spec)
        assert (len(encode_header(header)), len(body)) == (header_bytes, body_bytes)
        envelope = encode_message("bev", header, data)
        assert len(envelope) == len(data) + header_bytes + framing
        assert envelope[20:23] == b"\xc5" + header_bytes.to_bytes(2, "big")  # the header's bin16
