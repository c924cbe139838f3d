"""The vehicle keeps an RSU message only if it is valid, and lets into its mailbox only one the
RSU signed: each message it refuses, it counts under one named reason.

The feeds (vehicle_client/rsu_feed.py, tile_feed.py) are given random bytes, mutated messages
(benchmarks/fuzz_inputs.py, choices drawn by hypothesis) and valid messages of another shape,
grid, feature range or key; the gate (vehicle_client/gate.py) is given mutations of signed bev
messages arriving just after their capture, its RSU's meta verified and its key trusted, and must
let in only those whose signed bytes are unchanged, once.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import assume, given
from hypothesis import strategies as st

from benchmarks.bench_fuzz import GATE_REASONS, VEHICLE_REASONS, gate, vehicle
from benchmarks.fuzz_inputs import (
    ARRIVAL_US,
    CAPTURE_US,
    CODECS,
    GRID,
    HOSTILE,
    POSE,
    REGION,
    REMOVE,
    RSU,
    SHAPE,
    at,
    bev_message,
    features,
    mutate_message,
    nudges,
    pack,
    placed,
    places,
    seeds,
    signed_seeds,
    trust_store,
    unpack,
)
from shared.geometry import BevGrid, Pose
from shared.transport.bridge import LatestSlot, Received
from shared.wire import (
    BevHeader,
    CodecSpec,
    GridSpec,
    PoseSpec,
    decode_message,
    encode_message,
    encode_tensor,
    encode_tile,
)
from shared.wire.trust import Acceptance
from tests.fuzzing import Drawn
from vehicle_client.gate import Gate
from vehicle_client.rsu_feed import MAX_FEATURE, RsuFeed
from vehicle_client.rsu_meta import OK

VEHICLE_OUTCOMES = VEHICLE_REASONS | {"accepted"}
SIGNED_FIELDS = ("v", "type", "header", "payload")  # what signed_bytes covers of the envelope


@given(st.binary(max_size=4096))
def test_random_bytes_are_counted_under_one_reason(data: bytes) -> None:
    for kind in ("bev", "tile"):
        assert vehicle(kind, data) in VEHICLE_OUTCOMES
    assert gate(data) in GATE_REASONS


# ---------------------------------------------------------------------------- the feeds


@given(st.sampled_from(("bev", "tile")), st.data())
def test_the_vehicle_keeps_a_mutated_message_or_counts_one_reason(kind: str, data: st.DataObject) -> None:
    c = Drawn(data)
    assert vehicle(kind, mutate_message(c, c.pick(seeds()[kind]))) in VEHICLE_OUTCOMES


def bev_of(x: np.ndarray, grid: BevGrid, pose: Pose, spec: CodecSpec) -> bytes:
    payload, codec = encode_tensor(x, spec)
    header = BevHeader(
        rsu_id=RSU,
        seq=1,
        capture_ts_us=CAPTURE_US,
        send_ts_us=CAPTURE_US,
        grid=GridSpec.of(grid),
        world_from_grid=PoseSpec.of(pose),
        codec=codec,
        shape=list(x.shape),
    )
    return encode_message("bev", header, payload)


@given(
    st.integers(1, 8),
    st.sampled_from([0.5, 1.0, 2.0]),
    st.sampled_from([(4.0, 4.0), (4.0, 2.0), (8.0, 4.0), (2.0, 6.0)]),
)
def test_a_valid_message_of_another_shape_or_grid_is_bad_shape(
    channels: int, resolution: float, extent: tuple[float, float]
) -> None:
    grid = BevGrid(extent[0], extent[0], extent[1], extent[1], resolution)
    assume((channels, *grid.shape) != SHAPE or GridSpec.of(grid) != GRID)
    x = np.zeros((channels, *grid.shape), np.float32)
    outcome = vehicle("bev", bev_of(x, grid, POSE.to_pose(), CODECS["fp16/none"]))
    assert outcome == "bad_shape"


@given(st.floats(-3e38, 3e38), st.integers(0, math.prod(SHAPE) - 1))
def test_a_feature_past_the_fp16_range_is_bad_values(value: float, index: int) -> None:
    x = features()
    x.flat[index] = value
    outcome = vehicle("bev", bev_of(x, GRID.to_grid(), POSE.to_pose(), CODECS["fp32/none"]))
    assert outcome == ("bad_values" if abs(float(np.float32(value))) > MAX_FEATURE else "accepted")


@given(
    st.floats(-1e6, 1e6),
    st.floats(-1e6, 1e6),
    st.floats(-math.pi, math.pi),
    st.floats(-10.0, 10.0),
    st.floats(-10.0, 10.0),
)
def test_a_frame_is_fused_only_where_its_grid_holds_the_ego(
    x: float, y: float, yaw: float, ego_x: float, ego_y: float
) -> None:
    """An RSU grid placed anywhere (and far away): the vehicle fuses its frame exactly when the ego
    lies inside it, by the geometry worked out here independently."""
    dx, dy = ego_x - x, ego_y - y  # the ego in the grid's frame: R(-yaw) (ego - t)
    local = (math.cos(yaw) * dx + math.sin(yaw) * dy, -math.sin(yaw) * dx + math.cos(yaw) * dy)
    g = GRID.to_grid()
    margins = (local[0] + g.rear, g.front - local[0], local[1] + g.right, g.left - local[1])
    assume(all(abs(m) > 1e-6 for m in margins))  # not on an edge, where rounding decides
    feed = RsuFeed(LatestSlot(), SHAPE, GRID)
    data = bev_of(features(), g, Pose.planar(x, y, yaw), CODECS["fp16/zstd"])
    feed.ingest(Received(key=f"v2i/demo/{RSU}/bev", payload=data, attachment=None, recv_us=CAPTURE_US))
    frame, _ = feed.best(CAPTURE_US, 1e3, None, np.array([ego_x, ego_y]))
    assert (frame is not None) == all(m > 0 for m in margins)


@given(st.text(max_size=40))
def test_a_message_on_any_key_is_kept_or_counted(key: str) -> None:
    feed = RsuFeed(LatestSlot(), SHAPE, GRID)
    feed.ingest(Received(key=key, payload=bev_message(CODECS["fp16/zstd"]), attachment=None, recv_us=0))
    assert (
        set(feed.rejected) <= {"bad_key", "bad_header"}
        and sum(feed.rejected.values()) + len(feed.history) == 1
    )


def test_an_accepted_tile_is_of_the_grid_the_refiner_reads() -> None:
    assert vehicle("tile", seeds()["tile"][0]) == "accepted"
    other = GridSpec.of(BevGrid(4.0, 4.0, 4.0, 4.0, 0.25))
    env = unpack(seeds()["tile"][0])
    header = {**unpack(env["header"]), "grid": other.model_dump()}
    tile = encode_tile(np.zeros(other.to_grid().shape, np.uint8))
    assert vehicle("tile", pack({**env, "header": pack(header), "payload": tile})) == "bad_shape"


# ---------------------------------------------------------------------------- the gate


def fresh_gate() -> Gate:
    """A gate whose replay cache is empty, the RSU's meta verified, its key trusted."""
    return Gate(Acceptance(trust_store(), REGION), {RSU: OK}.get)


def arriving(data: bytes) -> Received:
    return Received(key=f"v2i/{REGION}/{RSU}/bev", payload=data, attachment=None, recv_us=ARRIVAL_US)


def test_each_signed_seed_is_let_in_once() -> None:
    door = fresh_gate()
    for data in signed_seeds():
        assert door.reason(arriving(data), "bev") is None
        assert door.reason(arriving(data), "bev") == "replay"


@given(st.data())
def test_the_gate_lets_a_mutated_message_in_only_if_its_signed_bytes_are_unchanged(
    data: st.DataObject,
) -> None:
    """One known reason, or let in: then what it signs is the seed's (a mutation of the other
    envelope keys, or of the auth's, or one that changed nothing), and the same again is a replay.
    A fresh gate each time: one that let the seed in would call the unchanged copies replays."""
    c = Drawn(data)
    seed = c.pick(signed_seeds())
    message = mutate_message(c, seed)
    door = fresh_gate()
    why = door.reason(arriving(message), "bev")
    assert why is None or why in GATE_REASONS
    if why is None:
        assert decode_message(message).signed() == decode_message(seed).signed()
        assert door.reason(arriving(message), "bev") == "replay"


def test_every_change_to_what_is_signed_is_refused() -> None:
    """Each place of a signed message's header given every hostile value and each nudge of its
    own, or removed, and each signed envelope field likewise: the gate refuses every message whose
    signed fields are no longer the seed's (bytes for bytes), and lets in those that still are."""
    seed = unpack(signed_seeds()[0])
    header = unpack(seed["header"])
    changed = [
        {**seed, "header": pack(placed(header, path, value))}
        for path in places(header)
        for value in (*HOSTILE, *nudges(at(header, path)), *([REMOVE] if path else []))
    ]
    changed += [
        placed(seed, (field,), value)
        for field in SIGNED_FIELDS
        for value in (*HOSTILE, *nudges(seed[field]), REMOVE)
    ]
    signed = pack([(True, seed[field]) for field in SIGNED_FIELDS])
    for env in changed:
        unchanged = pack([(field in env, env.get(field)) for field in SIGNED_FIELDS]) == signed
        why = fresh_gate().reason(arriving(pack(env)), "bev")
        assert why is None or why in GATE_REASONS, why
        assert (why is None) == unchanged, (env.get("type"), why)
