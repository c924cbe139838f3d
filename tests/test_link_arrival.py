"""The emulated link's receiving end: link stamps and the hold that honours them."""

from __future__ import annotations

import threading
import time

import msgpack

from shared.transport.link_arrival import MAX_STAMP_BYTES, ArrivalHold, LinkStamp, wall_us


def test_stamp_round_trip_and_foreign_attachments() -> None:
    stamp = LinkStamp(1_700_000_000_000_000, 1_700_000_000_123_456)
    assert LinkStamp.decode(stamp.encode()) == stamp
    assert len(stamp.encode()) <= MAX_STAMP_BYTES
    fields = {"link_departure_us": 5, "link_arrival_us": 9}
    foreign = [
        None,
        b"",
        b"3 1700000000",  # another application's attachment
        b"\xc1",  # not msgpack
        msgpack.packb([1, 2]),
        msgpack.packb({"link_arrival_us": 9}),  # departure missing
        msgpack.packb({**fields, "link_arrival_us": "soon"}),
        msgpack.packb({**fields, "link_arrival_us": True}),
        msgpack.packb({**fields, "link_arrival_us": 4}),  # arrives before it left
        msgpack.packb({**fields, "pad": "x" * 100}),  # too large to be a stamp: not parsed
    ]
    for attachment in foreign:
        assert LinkStamp.decode(attachment) is None, attachment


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
        stamps = [now + 60_000, now + 20_000, now + 40_000]
        got, done = collect(hold, stamps)
        assert done.wait(2.0)
        assert [i for i, _ in got] == [1, 2, 0]
        for i, handed in got:
            assert handed >= stamps[i]  # never early
            assert handed - stamps[i] < 250_000  # and not much late, even on a loaded machine
        counts = {"held": 3, "overdue": 0, "unstamped": 0, "ignored_stamps": 0, "release_errors": 0}
        assert hold.counts() == counts
    finally:
        hold.close()


def test_an_earlier_stamp_wakes_the_waiting_thread() -> None:
    hold = ArrivalHold()
    try:
        got: list[int] = []
        hold.offer(wall_us() + 1_500_000, got.append)
        time.sleep(0.05)  # the hold thread now waits for the 1.5 s stamp
        early = wall_us() + 50_000
        hold.offer(early, got.append)
        deadline = time.monotonic() + 1.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.005)
        assert got and got[0] >= early and got[0] - early < 400_000
    finally:
        hold.close()


def test_due_samples_pass_at_once_or_queue_in_time_order() -> None:
    hold = ArrivalHold()
    try:
        now = wall_us()
        got, done = collect(hold, [None, now - 5_000])  # nothing held: both handed on in the call
        assert [i for i, _ in got] == [0, 1] and done.is_set()
        got, done = collect(hold, [wall_us() + 30_000, None, wall_us() - 1_000])
        # one is held, so the due ones queue on the hold thread, ordered by time: ahead of it
        assert done.wait(2.0)
        assert [i for i, _ in got] == [1, 2, 0]
        counts = {"held": 1, "overdue": 2, "unstamped": 2, "ignored_stamps": 0, "release_errors": 0}
        assert hold.counts() == counts
    finally:
        hold.close()


def test_hold_ignores_stamps_too_far_ahead_and_survives_bad_releases() -> None:
    hold = ArrivalHold(max_hold_s=1.0)
    try:
        got: list[int] = []

        def boom(_now: int) -> None:
            raise RuntimeError("consumer failed")

        hold.offer(wall_us() + 10_000, boom)
        hold.offer(wall_us() + 3_600_000_000, got.append)  # an hour ahead: not parked for an hour
        hold.offer(wall_us() + 20_000, got.append)
        deadline = time.monotonic() + 2.0
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert len(got) == 2 and hold.release_errors == 1 and hold.pending() == 0
        assert hold.counts()["ignored_stamps"] == 1 and hold.counts()["release_errors"] == 1
    finally:
        hold.close()


def test_close_discards_held_samples_and_stops_the_thread() -> None:
    hold = ArrivalHold()
    got: list[int] = []
    hold.offer(wall_us() + 500_000, got.append)
    assert hold.pending() == 1
    hold.close()
    hold.offer(None, got.append)  # after close: dropped, never released
    hold.offer(wall_us() + 1_000, got.append)
    time.sleep(0.05)
    assert got == [] and hold.pending() == 0
    assert not hold._thread.is_alive()
