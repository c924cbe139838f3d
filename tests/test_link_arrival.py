"""The emulated link's receiving end: arrival stamps and the hold that honours them."""

from __future__ import annotations

import threading
import time

import msgpack

from shared.transport.link_arrival import ArrivalHold, decode_arrival, encode_arrival, wall_us


def test_stamp_round_trip_and_foreign_attachments() -> None:
    assert decode_arrival(encode_arrival(1_700_000_000_123_456)) == 1_700_000_000_123_456
    for foreign in (None, b"", b"3 1700000000", b"\xc1", msgpack.packb([1, 2]), msgpack.packb({"x": 1})):
        assert decode_arrival(foreign) is None
    assert decode_arrival(msgpack.packb({"link_arrival_us": "soon"})) is None
    assert decode_arrival(msgpack.packb({"link_arrival_us": True})) is None


def collect(hold: ArrivalHold, stamps: list[int | None]) -> tuple[list[tuple[int, int]], threading.Event]:
    """Offer one release per stamp; they record (index, hand-over µs)."""
    got: list[tuple[int, int]] = []
    done = threading.Event()

    def release_of(i: int):
        def release(now: int) -> None:
            got.append((i, now))
            if len(got) == len(stamps):
                done.set()

        return release

    for i, stamp in enumerate(stamps):
        hold.offer(stamp, release_of(i))
    return got, done


def test_hold_releases_at_the_stamp_in_time_order() -> None:
    hold = ArrivalHold()
    try:
        now = wall_us()
        stamps = [now + 60_000, now + 20_000, None, now - 5_000, now + 40_000]
        got, done = collect(hold, stamps)
        assert done.wait(2.0)
        # unstamped and overdue samples pass at once; the others in stamp order
        assert [i for i, _ in got] == [2, 3, 1, 4, 0]
        for i, handed in got:
            if stamps[i] is not None and stamps[i] > now:
                assert handed >= stamps[i]  # never early
                assert handed - stamps[i] < 250_000  # and not much late, even on a loaded machine
        assert (hold.held, hold.passed, hold.ignored) == (3, 2, 0)
    finally:
        hold.close()


def test_hold_ignores_stamps_too_far_ahead_and_survives_bad_releases() -> None:
    hold = ArrivalHold(max_hold_s=1.0)
    try:
        got: list[int] = []

        def boom(_now: int) -> None:
            raise RuntimeError("consumer failed")

        hold.offer(wall_us() + 10_000, boom)
        hold.offer(wall_us() + 3_600_000_000, got.append)  # an hour ahead: handed on at once
        assert len(got) == 1 and hold.ignored == 1
        hold.offer(wall_us() + 20_000, got.append)
        deadline = time.monotonic() + 2.0
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert len(got) == 2 and hold.release_errors == 1 and hold.pending() == 0
    finally:
        hold.close()


def test_close_discards_held_samples_and_stops_the_thread() -> None:
    hold = ArrivalHold()
    got: list[int] = []
    hold.offer(wall_us() + 500_000, got.append)
    assert hold.pending() == 1
    hold.close()
    hold.offer(wall_us() + 1_000, got.append)  # after close: dropped, never released
    time.sleep(0.05)
    assert got == [] and hold.pending() == 0
    assert not hold._thread.is_alive()
