"""Bridge between Zenoh callbacks (zenoh threads) and an asyncio loop.

zenoh-python has no asyncio API: a subscriber callback runs on a zenoh thread fed by a
bounded FIFO, and a slow callback stalls every subscriber of the session. So the callbacks
here only copy the bytes out of the sample and hand them to the loop:

* :class:`LatestSlot`: newest-frame-wins mailbox, one item per key (e.g. per RSU);
* :func:`subscribe_latest`: a subscriber that feeds a :class:`LatestSlot` (optionally through
  an :class:`~shared.transport.link_arrival.ArrivalHold`, the emulated radio's receiving end);
* :class:`LivelinessWatcher` / :func:`declare_alive`: the set of RSUs whose session lives;
* :func:`serve_queryable` / :func:`query_once`: request-reply for meta data.
"""

from __future__ import annotations

import asyncio
import threading
from collections import Counter
from collections.abc import Callable, Hashable
from dataclasses import dataclass, replace
from typing import Any, Generic, TypeVar

import zenoh

from shared.transport.keys import rsu_of_key
from shared.transport.link_arrival import ArrivalHold, LinkStamp, wall_us
from shared.transport.session import one_line

T = TypeVar("T")
_ANY = object()


@dataclass(frozen=True, slots=True)
class Received:
    """One sample as copied out of Zenoh by the subscriber callback."""

    key: str
    payload: bytes
    attachment: bytes | None
    recv_us: int  # wall clock µs when the application got it (Zenoh callback, or end of hold)
    hold_us: int = 0  # how long an ArrivalHold kept it after Zenoh delivered it
    stamp: LinkStamp | None = None  # the emulated link's stamp, when it went through an ArrivalHold

    @property
    def zenoh_us(self) -> int:
        """When Zenoh delivered it (the subscriber callback started)."""
        return self.recv_us - self.hold_us


class LatestSlot(Generic[T]):
    """Newest-item-wins mailbox written from any thread, read from one asyncio loop.

    ``put_threadsafe`` never blocks beyond a short lock: it stores the item under its key,
    replacing (and counting as ``dropped_stale``) an item of that key not read yet, and wakes
    the loop with ``call_soon_threadsafe`` (at most one pending wake-up at a time). Memory is
    bounded by one item per key however slow the consumer is.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self._lock = threading.Lock()
        self._items: dict[Hashable, T] = {}
        self._loop = loop
        self._wake_pending = False
        self._event = asyncio.Event()
        self.put_count = 0
        self.dropped_stale = 0
        self.rejected = 0  # samples a subscriber callback refused (see subscribe_latest)
        self.rejected_by: Counter[str] = Counter()  # the same, by reason

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """Wake ``loop`` on new items (done by ``get`` and ``subscribe_latest`` too)."""
        with self._lock:
            if self._loop is not None and self._loop is not loop:
                raise RuntimeError("LatestSlot is already bound to another event loop")
            self._loop = loop

    def put_threadsafe(self, item: T, key: Hashable = None) -> None:
        """Store ``item`` as the newest of ``key``; callable from any thread, never blocks."""
        with self._lock:
            self.put_count += 1
            if key in self._items:
                self.dropped_stale += 1
                del self._items[key]  # re-insert at the end: get() serves the oldest news first
            self._items[key] = item
            loop = self._loop
            if loop is None or self._wake_pending:
                return
            self._wake_pending = True
        try:
            loop.call_soon_threadsafe(self._wake)
        except RuntimeError:  # loop closed: nobody is waiting any more
            pass

    def count_rejected(self, reason: str = "bad_key") -> None:
        """One more sample a subscriber callback refused; callable from any thread."""
        with self._lock:
            self.rejected += 1
            self.rejected_by[reason] += 1

    def _wake(self) -> None:
        with self._lock:
            self._wake_pending = False
        self._event.set()

    def take_latest(self, key: Hashable = None) -> T | None:
        """The unread newest item of ``key`` (removed), or ``None``; never waits."""
        with self._lock:
            return self._items.pop(key, None)

    def take_all(self) -> dict[Hashable, T]:
        """Every unread item, by key (all removed); never waits."""
        with self._lock:
            items, self._items = self._items, {}
            return items

    def pending(self) -> int:
        """Number of keys with an unread item."""
        with self._lock:
            return len(self._items)

    async def get(self, key: Any = _ANY) -> T:
        """Wait for an unread item of ``key`` (default: of any key, oldest update first)."""
        self.bind(asyncio.get_running_loop())
        while True:
            with self._lock:
                if key is _ANY:
                    if self._items:
                        first = next(iter(self._items))
                        return self._items.pop(first)
                elif key in self._items:
                    return self._items.pop(key)
            self._event.clear()
            # A put between the check and clear() has scheduled _wake, which runs after us.
            await self._event.wait()


def subscribe_latest(
    session: zenoh.Session,
    key_expr: str,
    loop: asyncio.AbstractEventLoop,
    slot: LatestSlot[Received],
    key_fn: Callable[[Received], Hashable] | None = None,
    hold: ArrivalHold | None = None,
    check: Callable[[Received], str | None] | None = None,
) -> zenoh.Subscriber:
    """Subscribe to ``key_expr``; each sample goes to ``slot`` under ``key_fn(received)``.

    The callback (zenoh thread) only stamps the receive time, copies payload and attachment
    to ``bytes`` and stores them: all decoding happens on the loop. Default ``key_fn``: the
    sample's key expression (one slot entry per RSU for ``v2i/<region>/*/bev``). A sample
    ``key_fn`` rejects (raises) is dropped and counted in ``slot.rejected``; so is one for which
    ``check`` names a reason (counted by it in ``slot.rejected_by``): a check made here, before
    the sample may replace the newest one, keeps a flood of bad samples from pushing the good
    ones out of the slot. With ``hold``, a
    sample carrying a link-emulation stamp reaches ``slot`` at its stamped arrival time
    (``recv_us`` is then the hand-over time, ``hold_us`` the wait).
    Undeclare the returned subscriber (or close the session) to stop.
    """
    slot.bind(loop)

    def on_sample(sample: zenoh.Sample) -> None:
        recv_us = wall_us()
        attachment = sample.attachment
        item = Received(
            key=str(sample.key_expr),
            payload=sample.payload.to_bytes(),
            attachment=attachment.to_bytes() if attachment is not None else None,
            recv_us=recv_us,
        )
        try:
            key = key_fn(item) if key_fn is not None else item.key
        except Exception:
            slot.count_rejected()
            return
        why = check(item) if check is not None else None
        if why is not None:
            slot.count_rejected(why)
            return
        if hold is None:
            slot.put_threadsafe(item, key)
            return

        stamp = LinkStamp.decode(item.attachment)

        def release(now_us: int) -> None:
            slot.put_threadsafe(
                replace(item, recv_us=now_us, hold_us=now_us - item.recv_us, stamp=stamp), key
            )

        hold.offer(stamp.arrival_us if stamp is not None else None, release)

    return session.declare_subscriber(key_expr, on_sample)


class LivelinessWatcher:
    """The set of live liveliness tokens matching ``key_expr`` (e.g. every RSU of a region).

    Uses ``history=True`` so tokens declared before the watcher are reported too. A token
    disappears (DELETE) when its owner undeclares it, closes its session, or dies (the router
    notices the closed connection). ``changed`` is set on the loop at each change.
    """

    def __init__(self, session: zenoh.Session, key_expr: str, loop: asyncio.AbstractEventLoop) -> None:
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._loop = loop
        self.changed = asyncio.Event()
        self._subscriber = session.liveliness().declare_subscriber(key_expr, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            before = len(self._alive)
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(key)
            if len(self._alive) == before:
                return
        try:
            self._loop.call_soon_threadsafe(self.changed.set)
        except RuntimeError:  # loop closed
            pass

    @property
    def alive(self) -> frozenset[str]:
        """Key expressions of the live tokens."""
        with self._lock:
            return frozenset(self._alive)

    def alive_rsus(self) -> set[tuple[str, str]]:
        """``(region, rsu_id)`` of the live tokens that are V2I keys (others ignored)."""
        rsus = set()
        for key in self.alive:
            try:
                region, rsu_id, _ = rsu_of_key(key)
            except ValueError:
                continue
            rsus.add((region, rsu_id))
        return rsus

    async def wait_until(self, predicate: Callable[[frozenset[str]], bool], timeout_s: float) -> bool:
        """Wait until ``predicate(alive)`` holds; ``False`` if it still does not after ``timeout_s``."""
        deadline = asyncio.get_running_loop().time() + timeout_s
        while not predicate(self.alive):
            self.changed.clear()
            if predicate(self.alive):
                break
            remaining = deadline - asyncio.get_running_loop().time()
            if remaining <= 0:
                return False
            try:
                await asyncio.wait_for(self.changed.wait(), remaining)
            except TimeoutError:
                return predicate(self.alive)
        return True

    def close(self) -> None:
        """Stop watching."""
        self._subscriber.undeclare()


def declare_alive(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare the liveliness token ``key``; keep the token referenced while alive."""
    return session.liveliness().declare_token(key)


def serve_queryable(
    session: zenoh.Session, key: str, reply_bytes_fn: Callable[[str], bytes]
) -> zenoh.Queryable:
    """Answer queries on the concrete key ``key`` with ``reply_bytes_fn(parameters)``.

    ``parameters`` is the selector's parameter string (``"a=1;b=2"`` for ``key?a=1;b=2``).
    The callback runs on a zenoh thread: keep ``reply_bytes_fn`` short (precomputed bytes).
    An exception becomes an error reply with a one-line message.
    """

    def on_query(query: zenoh.Query) -> None:
        with query:  # drops (finalizes) the query so the querier does not wait for its timeout
            try:
                payload = reply_bytes_fn(str(query.parameters))
            except Exception as exc:
                query.reply_err(f"{type(exc).__name__}: {one_line(exc)}")
                return
            query.reply(key, payload)

    return session.declare_queryable(key, on_query)


def _get_first(session: zenoh.Session, selector: str, timeout_s: float) -> bytes | None:
    for reply in session.get(selector, timeout=timeout_s):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
    return None


async def query_once(session: zenoh.Session, selector: str, timeout_s: float) -> bytes | None:
    """Payload of the first successful reply to ``selector``; ``None`` on timeout or error replies.

    The blocking ``session.get`` runs in the loop's default executor.
    """
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(None, _get_first, session, selector, timeout_s)
