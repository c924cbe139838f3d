"""Receiving end of the emulated radio link: hold each sample until the radio would deliver it.

The RSU's :class:`~shared.transport.link.LinkSender` publishes a message once the emulated
radio has finished sending it and attaches, as the Zenoh attachment, a :class:`LinkStamp`:
the wall-clock publish (departure) time and the time the radio would hand the message to
the vehicle (end of serialization + latency + jitter). The loopback Zenoh hop (~1 ms
through a router on these machines) then plays the part of the air: the vehicle holds the
sample until the stamped arrival, so the application sees the radio model's delivery times
rather than radio model + testbed hop. A sample that arrives after its stamp (the hop took
longer than the emulated latency, as on the ideal link) is handed on at once and counted
as overdue. What the hop itself took (Zenoh delivery - departure) stays measurable: the
vehicle reports it as ``transport_ms``.

The stamp is testbed metadata, not part of the V2I message (docs/PROTOCOL.md 1.1): a sample
without one, or with one this module cannot read, is handed on at once. Stamps more than
``max_hold_s`` ahead are ignored (and counted), so a broken or hostile stamp cannot park
messages. Both ends read the same clock: the scheme is for processes on one host.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import msgpack

DEPARTURE_FIELD, ARRIVAL_FIELD = "link_departure_us", "link_arrival_us"
MAX_STAMP_BYTES = 64  # a stamp is ~45 bytes; anything larger is not one (and is not parsed)
DEFAULT_MAX_HOLD_S = 2.0  # above any profile's latency + serialization + one frame of backlog


def wall_us() -> int:
    """Wall clock in microseconds since the Unix epoch (the clock every V2I stamp uses)."""
    return time.time_ns() // 1000


@dataclass(frozen=True, slots=True)
class LinkStamp:
    """When the message left the emulated radio (was published) and when the radio delivers it."""

    departure_us: int
    arrival_us: int

    def encode(self) -> bytes:
        """The attachment: a msgpack map of the two wall-clock µs fields."""
        return msgpack.packb({DEPARTURE_FIELD: self.departure_us, ARRIVAL_FIELD: self.arrival_us})

    @staticmethod
    def decode(attachment: bytes | None) -> LinkStamp | None:
        """The stamp in ``attachment``, or ``None`` if it is not a (sane) link stamp."""
        if not attachment or len(attachment) > MAX_STAMP_BYTES:
            return None
        try:
            value = msgpack.unpackb(attachment)
        except Exception:  # msgpack raises several unrelated types on garbage
            return None
        if not isinstance(value, dict):
            return None
        times = [value.get(DEPARTURE_FIELD), value.get(ARRIVAL_FIELD)]
        if not all(isinstance(t, int) and not isinstance(t, bool) for t in times) or times[1] < times[0]:
            return None
        return LinkStamp(*times)


Release = Callable[[int], None]  # called with the wall-clock µs of the hand-over


class ArrivalHold:
    """Releases callbacks at their stamped wall-clock times, in time order, on its own thread.

    ``offer`` is called from Zenoh callback threads and never blocks beyond a short lock.
    A sample already due is released at once by the caller, unless samples are still held:
    then it queues behind those with earlier stamps, so a late hold thread never lets a
    newer frame overtake an older one. Releases run on the hold thread otherwise, always
    under the lock, so strictly in order (keep them short: e.g.
    ``LatestSlot.put_threadsafe``). The thread waits on a condition variable with a
    timeout, which on Linux wakes within ~0.1 ms.
    """

    def __init__(self, max_hold_s: float = DEFAULT_MAX_HOLD_S) -> None:
        self.max_hold_us = int(max_hold_s * 1e6)
        self._heap: list[tuple[int, int, Release]] = []
        self._order = itertools.count()  # ties keep offer order
        self._cond = threading.Condition()
        self._closed = False
        self.held = 0  # samples that waited for their stamp
        self.overdue = 0  # stamped samples that arrived after their stamped time
        self.unstamped = 0  # samples without a readable stamp (handed on at once)
        self.ignored = 0  # stamps further ahead than max_hold_s
        self.release_errors = 0
        self._thread = threading.Thread(target=self._run, name="link-arrival", daemon=True)
        self._thread.start()

    def offer(self, arrival_us: int | None, release: Release) -> None:
        """Run ``release(now_us)`` at ``arrival_us``; now if it is ``None``, past or too far ahead."""
        now = wall_us()
        with self._cond:
            if self._closed:
                return
            if arrival_us is None:
                self.unstamped += 1
            elif arrival_us - now > self.max_hold_us:
                self.ignored += 1
                arrival_us = None
            elif arrival_us <= now:
                self.overdue += 1
            else:
                self.held += 1
            due = now if arrival_us is None or arrival_us <= now else arrival_us
            if due > now or self._heap:
                heapq.heappush(self._heap, (due, next(self._order), release))
                self._cond.notify()
            else:
                self._release(release, now)

    def pending(self) -> int:
        """Samples held, not released yet."""
        with self._cond:
            return len(self._heap)

    def counts(self) -> dict[str, int]:
        with self._cond:
            return {
                "held": self.held,
                "overdue": self.overdue,
                "unstamped": self.unstamped,
                "ignored_stamps": self.ignored,
                "release_errors": self.release_errors,
            }

    def close(self) -> None:
        """Stop the thread; held samples are discarded (the receiver is going away)."""
        with self._cond:
            self._closed = True
            self._heap.clear()
            self._cond.notify()
        self._thread.join(timeout=1.0)

    def _release(self, release: Release, now_us: int) -> None:
        """Called with the lock held, so that releases happen strictly in order."""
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
