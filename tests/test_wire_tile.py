"""The ``tile`` message: its PNG payload, what a decoder refuses, and the vehicle's tile feed."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from shared.geometry import BevGrid, Pose
from shared.transport.bridge import LatestSlot, Received
from shared.transport.keys import region_wildcard, tile_key
from shared.wire import (
    GridSpec,
    PoseSpec,
    TileHeader,
    WireError,
    decode_message,
    decode_tile,
    encode_message,
    encode_tile,
)
from vehicle_client.tile_feed import TileFeed

TILE_GRID = BevGrid(4.0, 4.0, 4.0, 4.0, 0.5)  # 16 x 16 cells around the world origin
SPEC = GridSpec.of(TILE_GRID)


def tile(seed: int = 0) -> np.ndarray:
    out = np.random.default_rng(seed).integers(1, 256, TILE_GRID.shape).astype(np.uint8)
    out[:, :3] = 0  # unseen
    return out


def message(
    seq: int, capture_us: int, rsu_id: str = "rsu-a", grid: GridSpec = SPEC, payload: bytes | None = None
) -> bytes:
    header = TileHeader(
        rsu_id=rsu_id,
        seq=seq,
        capture_ts_us=capture_us,
        grid=grid,
        world_from_grid=PoseSpec.of(Pose.identity()),
    )
    return encode_message("tile", header, encode_tile(tile(seq)) if payload is None else payload)


def test_a_tile_crosses_the_wire_exactly() -> None:
    data = message(3, 1_000_000)
    msg = decode_message(data)
    assert msg.type == "tile" and msg.header.grid == SPEC and msg.header.encoding == "png"
    np.testing.assert_array_equal(decode_tile(msg.payload, TILE_GRID.shape), tile(3))
    assert tile_key("demo", "rsu-a") == "v2i/demo/rsu-a/tile" and region_wildcard("demo", "tile").endswith(
        "*/tile"
    )


@pytest.mark.parametrize(
    ("payload", "says"),
    [
        (b"GIF89a not a png at all, long enough to hold a header", "not a PNG"),
        (cv2.imencode(".png", np.zeros((16, 16, 3), np.uint8))[1].tobytes(), "colour type 2"),
        (cv2.imencode(".png", np.zeros((16, 17), np.uint8))[1].tobytes(), "16 x 17"),
        (cv2.imencode(".png", np.zeros((16, 16), np.uint16))[1].tobytes(), "16-bit"),
        (encode_tile(tile())[:60], "corrupt"),
    ],
)
def test_a_bad_tile_payload_is_refused_in_one_line(payload: bytes, says: str) -> None:
    with pytest.raises(WireError) as info:
        decode_tile(payload, TILE_GRID.shape)
    assert (
        info.value.reason == "bad_payload" and says in info.value.message and "\n" not in info.value.message
    )


def test_a_tile_bigger_than_the_limit_is_refused_before_it_is_unpacked() -> None:
    with pytest.raises(WireError, match="exceeds the limit"):
        decode_tile(encode_tile(tile()), (8192, 8192))
    with pytest.raises(WireError, match="uint8"):
        encode_tile(np.zeros((4, 4), np.float32))


def arrive(feed: TileFeed, data: bytes, key: str = "v2i/demo/rsu-a/tile") -> None:
    feed.ingest(Received(key=key, payload=data, attachment=None, recv_us=0))


def test_the_feed_keeps_the_newest_valid_tile_and_counts_the_rest() -> None:
    feed = TileFeed(LatestSlot(), SPEC, max_age_s=10.0)
    arrive(feed, message(1, 2_000_000))
    arrive(feed, message(0, 1_000_000))  # overtaken by a newer one
    arrive(feed, message(1, 2_000_000))  # a copy
    arrive(feed, b"\xc1 not msgpack")
    arrive(feed, message(2, 3_000_000, rsu_id="rsu-b"))  # on rsu-a's key
    arrive(feed, message(3, 3_000_000, grid=GridSpec.of(BevGrid(4.0, 4.0, 4.0, 4.0, 0.25))))
    arrive(feed, message(4, 3_000_000, payload=b"\x89PNG\r\n\x1a\n broken"))
    arrive(feed, message(5, 3_000_000), key="v2i/demo/tile")
    assert feed.rejected == {
        "not_newer": 2,
        "not_msgpack": 1,
        "bad_header": 1,
        "bad_shape": 1,
        "bad_payload": 1,
        "bad_key": 1,
    }
    assert list(feed.held) == ["rsu-a"] and feed.held["rsu-a"].header.seq == 1
    counts = feed.counts()
    assert counts["received"] == 8 and counts["used"] == 0 and counts["bytes"] > 0


def test_a_frame_reads_the_tile_of_the_rsu_it_fuses_never_an_old_one() -> None:
    feed = TileFeed(LatestSlot(), SPEC, max_age_s=10.0)
    arrive(feed, message(1, 2_000_000))
    arrive(feed, message(2, 2_500_000, rsu_id="rsu-b"), key="v2i/demo/rsu-b/tile")
    here = Pose.identity()
    assert feed.view(3_000_000, here, "rsu-a").tile.equal(torch.from_numpy(tile(1)))
    assert feed.view(3_000_000, here, "rsu-b").tile.equal(torch.from_numpy(tile(2)))
    assert feed.view(3_000_000, here, None) is None  # fusing no RSU (link down): no tile, as fitted
    assert feed.view(3_000_000, here, "rsu-c") is None  # an RSU that sent none
    assert feed.view(13_000_000, here, "rsu-a") is None  # older than 10 s now
    view = feed.view(3_000_000, Pose.from_xyz_ypr(1.0, 2.0, 0.0, 0.0), "rsu-a")
    torch.testing.assert_close(view.grid_from_ego[:2, 3], torch.tensor([1.0, 2.0]))
    assert view.grid == TILE_GRID and feed.used == 3
