"""The vehicle's RSU feed: what it accepts, what it rejects and counts, which frame it fuses."""

from __future__ import annotations

import numpy as np

from shared.geometry import BevGrid, Pose
from shared.transport.bridge import LatestSlot, Received
from shared.wire import BevHeader, CodecSpec, GridSpec, PoseSpec, encode_message, encode_tensor
from vehicle_client.rsu_feed import RsuFeed

GRID = GridSpec.of(BevGrid(2.0, 2.0, 2.0, 2.0, 1.0))  # 4 x 4 cells around the world origin
SHAPE = (3, 4, 4)


def message(seq: int, capture_us: int, rsu_id: str = "rsu-a", shape: tuple[int, ...] = SHAPE) -> bytes:
    tensor = np.random.default_rng(seq).standard_normal(shape).astype(np.float32)
    payload, spec = encode_tensor(tensor, CodecSpec(quant="fp16", compression="none"))
    header = BevHeader(
        rsu_id=rsu_id,
        seq=seq,
        capture_ts_us=capture_us,
        send_ts_us=capture_us + 10,
        grid=GRID,
        world_from_grid=PoseSpec.of(Pose.identity()),
        codec=spec,
        shape=list(shape),
    )
    return encode_message("bev", header, payload)


def arrive(feed: RsuFeed, data: bytes, key: str = "v2i/demo/rsu-a/bev") -> None:
    feed.ingest(Received(key=key, payload=data, attachment=None, recv_us=0))


def test_a_restarted_rsu_s_frames_are_kept_beside_the_old_ones() -> None:
    feed = RsuFeed(LatestSlot(), SHAPE, GRID)  # copies are the gate's to refuse (tests/test_gate.py)
    for seq in range(3):
        arrive(feed, message(seq, 1_000_000 + seq * 100_000))
    arrive(feed, message(0, 5_000_000))  # restarted: seq from 0 again, later capture times
    assert feed.rejected == {} and len(feed.history["rsu-a"]) == 4
    assert feed.received == 4 and len(feed.bytes) == 4


def test_bad_messages_are_counted_by_reason_and_never_kept() -> None:
    feed = RsuFeed(LatestSlot(), SHAPE, GRID)
    arrive(feed, b"\xc1 not msgpack")
    arrive(feed, message(0, 1_000_000, rsu_id="rsu-b"))  # published on rsu-a's key
    arrive(feed, message(1, 1_000_000, shape=(5, 4, 4)))  # not what the model fuses
    arrive(feed, message(2, 1_000_000), key="v2i/demo/bev")  # not a V2I key
    assert feed.rejected == {"not_msgpack": 1, "bad_header": 1, "bad_shape": 1, "bad_key": 1}
    assert feed.history == {} and feed.received == 4


def test_a_message_of_absurd_finite_features_is_rejected_not_fused() -> None:
    feed = RsuFeed(LatestSlot(), SHAPE, GRID)
    for seq, value in enumerate((1e30, -7e4, 6e4)):
        tensor = np.full(SHAPE, value, np.float32)
        payload, spec = encode_tensor(tensor, CodecSpec(quant="fp32", compression="none"))
        header = BevHeader(
            rsu_id="rsu-a",
            seq=seq,
            capture_ts_us=1_000_000 + seq,
            send_ts_us=1_000_000 + seq,
            grid=GRID,
            world_from_grid=PoseSpec.of(Pose.identity()),
            codec=spec,
            shape=list(SHAPE),
        )
        arrive(feed, encode_message("bev", header, payload))
    # 1e30 would turn the vehicle's whole map into NaN; 6e4 is within the fp16 range: fused
    assert feed.rejected == {"bad_values": 2} and [f.header.seq for f in feed.history["rsu-a"]] == [2]


def test_sync_takes_the_closest_capture_async_the_newest_fresh_one() -> None:
    feed = RsuFeed(LatestSlot(), SHAPE, GRID)
    for seq, capture in enumerate((1_000_000, 1_100_000, 1_200_000)):
        arrive(feed, message(seq, capture))
    closest, _ = feed.best(1_090_000, staleness_ms=600, window_ms=50)
    assert closest is not None and closest.header.seq == 1
    newest, _ = feed.best(1_250_000, staleness_ms=600, window_ms=None)
    assert newest is not None and newest.header.seq == 2
    none, too_old = feed.best(3_000_000, staleness_ms=600, window_ms=None)
    assert none is None and too_old
    assert feed.stale_count() == 1  # seq 0 was never fused
