"""Receiving end of the emulated radio link: hold each sample until the radio would deliver it.

The RSU's :class:`~shared.transport.link.LinkSender` publishes a message once the emulated
radio has finished sending it and attaches, as the Zenoh attachment, the wall-clock time
the radio would hand it to the vehicle (end of serialization + latency + jitter). The
loopback Zenoh hop (~1 ms through a router on these machines) then plays the part of the
air: the vehicle holds the sample until the stamped time, so the application sees the
radio model's delivery times rather than radio model + testbed hop. A sample that arrives
after its stamp (the hop took longer than the emulated latency, as on the ideal link) is
handed on at once, late by what the hop cost.

The stamp is testbed metadata, not part of the V2I message (docs/PROTOCOL.md, "Link
emulation stamp"): a sample without one, or with one this module cannot read, is handed on
at once. Stamps more than ``max_hold_s`` ahead are ignored (and counted), so a broken or
hostile stamp cannot park messages. Both ends read the same clock: run on one host.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections.abc import Callable

import msgpack

ARRIVAL_FIELD = "link_arrival_us"
DEFAULT_MAX_HOLD_S = 5.0  # above any profile's latency + one frame period of backlog


def wall_us() -> int:
    """Wall clock in microseconds since the Unix epoch (the clock every V2I stamp uses)."""
    return time.time_ns() // 1000


def encode_arrival(arrival_us: int) -> bytes:
    """The attachment announcing delivery at ``arrival_us`` (msgpack map, one int field)."""
    return msgpack.packb({ARRIVAL_FIELD: int(arrival_us)})


def decode_arrival(attachment: bytes | None) -> int | None:
    """The stamped arrival time, or ``None`` if ``attachment`` is not a link stamp."""
    if not attachment:
        return None
    try:
        value = msgpack.unpackb(attachment)
    except Exception:  # msgpack raises several unrelated types on garbage
        return None
    arrival = value.get(ARRIVAL_FIELD) if isinstance(value, dict) else None
    return arrival if isinstance(arrival, int) and not isinstance(arrival, bool) else None


Release = Callable[[int], None]  # called with the wall-clock µs of the hand-over


class ArrivalHold:
    """Releases callbacks at their stamped wall-clock times, in time order, on its own thread.

    ``offer`` is called from Zenoh callback threads and never blocks beyond a short lock;
    releases run on the hold thread (keep them short: e.g. ``LatestSlot.put_threadsafe``).
    The thread waits on a condition variable with a timeout, which on Linux wakes within
    ~0.1 ms: no coarse event-loop timers involved.
    """

    def __init__(self, max_hold_s: float = DEFAULT_MAX_HOLD_S) -> None:
        self.max_hold_us = int(max_hold_s * 1e6)
        self._heap: list[tuple[int, int, Release]] = []
        self._order = itertools.count()  # ties keep offer order
        self._cond = threading.Condition()
        self._closed = False
        self.held = 0  # samples that waited for their stamp
        self.passed = 0  # samples handed on at once (no stamp, or already due)
        self.ignored = 0  # stamps further ahead than max_hold_s
        self.release_errors = 0
        self._thread = threading.Thread(target=self._run, name="link-arrival", daemon=True)
        self._thread.start()

    def offer(self, arrival_us: int | None, release: Release) -> None:
        """Run ``release(now_us)`` at ``arrival_us``, or now if it is ``None``, past or too far ahead."""
        now = wall_us()
        if arrival_us is not None and arrival_us - now > self.max_hold_us:
            self.ignored += 1
            arrival_us = None
        if arrival_us is None or arrival_us <= now:
            self.passed += 1
            self._release(release, now)
            return
        with self._cond:
            if self._closed:
                return
            self.held += 1
            heapq.heappush(self._heap, (arrival_us, next(self._order), release))
            self._cond.notify()

    def pending(self) -> int:
        """Samples held, not released yet."""
        with self._cond:
            return len(self._heap)

    def close(self) -> None:
        """Stop the thread; held samples are discarded (the receiver is going away)."""
        with self._cond:
            self._closed = True
            self._heap.clear()
            self._cond.notify()
        self._thread.join(timeout=1.0)

    def _release(self, release: Release, now_us: int) -> None:
        try:
            release(now_us)
        except Exception:  # one bad consumer call must not stop later deliveries
            self.release_errors += 1

    def _run(self) -> None:
        while True:
            with self._cond:
                while True:
                    if self._closed:
                        return
                    if not self._heap:
                        self._cond.wait()
                        continue
                    wait_s = (self._heap[0][0] - wall_us()) / 1e6
                    if wait_s <= 0:
                        break
                    self._cond.wait(wait_s)  # a new, earlier stamp wakes us through notify
                _, _, release = heapq.heappop(self._heap)
            self._release(release, wall_us())
