"""Application-level emulation of the RSU -> vehicle radio link (netem is not available).

The RSU sends every message through a :class:`LinkSender`: the message is held back until
the emulated radio has finished sending it (queueing + serialization), or dropped if the
radio would lose it, and only then published on Zenoh with its delivery time attached. The
vehicle's :class:`~shared.transport.link_arrival.ArrivalHold` hands it on at that time: the
Zenoh hop (~1 ms on loopback through a router) so runs inside the emulated latency instead
of on top of it, and the vehicle receives bytes when a radio would deliver them.

Model (:meth:`EmulatedLink.schedule`), one FIFO serializer per link:

* a message of ``B`` bytes starts at ``max(now, link_free_at)`` and occupies the link for
  ``B * 8 / bandwidth`` seconds (back-to-back messages queue behind each other);
* it arrives ``latency + jitter`` later, jitter being half-normal (a normal sample of
  standard deviation ``jitter_ms`` truncated at 0, i.e. ``|N(0, jitter)|``): ``latency`` is
  the floor, jitter only ever adds delay;
* delivery stays in FIFO order: a message never arrives before the one sent before it (a
  late one holds those behind it, like in-order delivery of a MAC/RLC layer). Jitter can
  thus bunch messages up but never reorder them;
* it is lost if any of its ``ceil(B / mtu)`` fragments is lost, fragments being lost
  independently with probability ``loss`` (no retransmission: broadcast radio). A lost
  message still occupied the link.
"""

from __future__ import annotations

import asyncio
import inspect
import math
import random
import time
from collections import Counter, deque
from collections.abc import Awaitable, Callable
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from shared.transport.link_arrival import LinkStamp, wall_us

GEONET_MTU_BYTES = 1398  # ETSI GeoNetworking payload per 802.11p frame (1500 - headers)
# uvloop timers fire in whole milliseconds, late by ~0.5 ms on average: the last stretch
# before a departure is slept with time.sleep (blocking the loop at most this long)
FINE_SLEEP_S = 1.5e-3


class LinkProfile(BaseModel):
    """Figures of one radio link. ``bandwidth_mbps=None`` means unlimited."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    bandwidth_mbps: float | None = Field(default=None, gt=0)
    latency_ms: float = Field(default=0.0, ge=0)
    jitter_ms: float = Field(default=0.0, ge=0)
    loss: float = Field(default=0.0, ge=0, lt=1, description="packet error rate per fragment")
    mtu_bytes: int = Field(default=GEONET_MTU_BYTES, gt=0)

    def fragments(self, nbytes: int) -> int:
        """Number of fragments a message of ``nbytes`` is sent as (at least one)."""
        return max(1, math.ceil(nbytes / self.mtu_bytes))

    def delivery_probability(self, nbytes: int) -> float:
        """Probability that a message of ``nbytes`` arrives: ``(1 - loss) ** fragments``."""
        return (1.0 - self.loss) ** self.fragments(nbytes)


IDEAL = LinkProfile(name="ideal")
"""No bandwidth limit, no latency, no loss: the bare Zenoh path."""

DSRC_6MBPS = LinkProfile(name="dsrc-6mbps", bandwidth_mbps=6.0, latency_ms=2.0, jitter_ms=0.5, loss=0.01)
"""DSRC / IEEE 802.11p (ETSI ITS-G5) at 6 Mbps, the common control-channel rate.

802.11p offers 3-27 Mbps in a 10 MHz channel; 6 Mbps (QPSK 1/2) is the usual default.
Air-interface latency is a few ms (2 ms here: channel access plus frame time).
Field measurements report packet error rates around 10% on line of sight towards the edge of
the range; we take 1% per fragment as the default, the near-range operating point of an RSU
covering its own intersection: with 215 fragments per 300 KB BEV frame even 1% loses ~88% of
the frames, and 10% would lose all of them (see ``dsrc-6mbps-edge``). Broadcast frames are not
acknowledged nor retransmitted, hence loss per fragment and no retransmission.
"""

DSRC_6MBPS_EDGE = DSRC_6MBPS.model_copy(update={"name": "dsrc-6mbps-edge", "loss": 0.10})
"""``dsrc-6mbps`` at the edge of its range: ~10% packet error rate per fragment."""

DSRC_27MBPS = LinkProfile(name="dsrc-27mbps", bandwidth_mbps=27.0, latency_ms=2.0, jitter_ms=0.5, loss=0.02)
"""DSRC / 802.11p at its top rate, 27 Mbps (64-QAM 3/4): less robust than 6 Mbps at the same
range, hence 2% per fragment."""

CV2X = LinkProfile(name="cv2x", bandwidth_mbps=20.0, latency_ms=15.0, jitter_ms=3.0, loss=0.005)
"""LTE-V2X / C-V2X sidelink (PC5), ~20 Mbps in a 20 MHz channel.

3GPP TS 22.186 (enhanced V2X requirements) sets 10-20 ms end-to-end latency targets for
sensor sharing at the lower automation levels: 15 ms here. HARQ blind retransmission makes
fragments a little more robust than 802.11p: 0.5%.
"""

LTE = LinkProfile(name="lte", bandwidth_mbps=10.0, latency_ms=50.0, jitter_ms=10.0, loss=0.0)
"""Cellular LTE uplink from the RSU through the operator network: ~10 Mbps up, ~50 ms one way.

HARQ and RLC acknowledged mode retransmit lost blocks, so residual loss is negligible; the
radio's trouble shows as latency and jitter instead.
"""

FIVE_G = LinkProfile(name="5g", bandwidth_mbps=100.0, latency_ms=23.5, jitter_ms=5.0, loss=0.0)
"""Commercial 5G (non-standalone): ~100 Mbps, ~47 ms round trip as measured on commercial
networks, i.e. 23.5 ms one way. Retransmitted like LTE: no residual loss."""

PROFILES: dict[str, LinkProfile] = {
    p.name: p for p in (IDEAL, DSRC_6MBPS, DSRC_6MBPS_EDGE, DSRC_27MBPS, CV2X, LTE, FIVE_G)
}


def get_profile(name: str) -> LinkProfile:
    """The named profile; ``ValueError`` listing the names otherwise."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown link profile {name!r} (known: {', '.join(PROFILES)})") from None


def check_profile_name(name: str) -> str:
    get_profile(name)
    return name


# a config field naming a profile: checked when the config is read, not when the link opens
LinkName = Annotated[str, AfterValidator(check_profile_name)]


class EmulatedLink:
    """Pure, deterministic link model: same seed and same calls give the same results.

    Times are seconds on whatever clock the caller uses consistently (``time.monotonic()``
    for :class:`LinkSender`); nothing here sleeps or reads a clock.
    """

    def __init__(self, profile: LinkProfile, seed: int = 0) -> None:
        self.profile = profile
        self._rng = random.Random(seed)
        self.link_free_at = -math.inf
        self.last_delivery = -math.inf
        self.sent = 0
        self.lost = 0
        self.bytes_sent = 0

    def serialization_s(self, nbytes: int) -> float:
        """Seconds the link is busy sending ``nbytes``."""
        bw = self.profile.bandwidth_mbps
        return 0.0 if bw is None else nbytes * 8 / (bw * 1e6)

    def schedule(self, nbytes: int, now_s: float) -> float | None:
        """Send ``nbytes`` at ``now_s``: its delivery time, or ``None`` if the link loses it.

        Draws exactly two random numbers per call (loss, jitter), so the outcome of a call
        depends only on the seed and the calls before it.
        """
        if nbytes < 0:
            raise ValueError(f"nbytes must be >= 0, got {nbytes}")
        p = self.profile
        start = max(now_s, self.link_free_at)
        self.link_free_at = start + self.serialization_s(nbytes)
        self.sent += 1
        self.bytes_sent += nbytes
        # All fragments survive with probability (1 - loss) ** n: one uniform draw decides it,
        # equivalent in distribution to n independent per-fragment Bernoulli draws.
        lost = self._rng.random() >= p.delivery_probability(nbytes)
        jitter_s = abs(self._rng.gauss(0.0, p.jitter_ms)) / 1e3 if p.jitter_ms > 0 else 0.0
        if lost:
            self.lost += 1
            return None
        deliver = max(self.link_free_at + p.latency_ms / 1e3 + jitter_s, self.last_delivery)
        self.last_delivery = deliver
        return deliver

    def backlog_s(self, now_s: float) -> float:
        """Seconds of queued transmission ahead of a message sent at ``now_s``."""
        return max(0.0, self.link_free_at - now_s)


PublishFn = Callable[[bytes, bytes], Awaitable[Any] | Any]  # (payload, arrival stamp attachment)


async def sleep_until(deadline_s: float) -> None:
    """Sleep until ``time.monotonic()`` reaches ``deadline_s``, to ~0.1 ms rather than the loop's 1 ms."""
    coarse = deadline_s - time.monotonic() - FINE_SLEEP_S
    if coarse > 0:
        await asyncio.sleep(coarse)
    rest = deadline_s - time.monotonic()
    if rest > 0:
        time.sleep(rest)


class LinkSender:
    """Sends payloads through an :class:`EmulatedLink` on the running asyncio loop.

    ``send`` schedules the payload and returns at once; a background task sleeps until each
    payload has left the emulated radio (end of its serialization, FIFO order; on
    ``time.monotonic()``: uvloop's ``loop.time()`` only has millisecond resolution) and then
    calls ``publish_fn(payload, stamp)``, ``stamp`` being the attachment that tells the
    receiver's ``ArrivalHold`` when the radio delivers it (an async function is awaited).
    Lost payloads are never published. ``publish_fn`` runs on the loop thread: a Zenoh put
    with BLOCK congestion control can block it while the router's queue is full, which on
    loopback does not happen at radio rates.
    """

    def __init__(self, link: EmulatedLink) -> None:
        self.link = link
        self._queue: asyncio.Queue[tuple[float, float, bytes, PublishFn, str]] = asyncio.Queue()
        self._task: asyncio.Task[None] | None = None
        # per tag (what the payload is: "bev", "tile"), the payloads published and those whose
        # publish_fn raised; the radio is one, whatever the payloads are
        self.published_by: Counter[str] = Counter()
        self.errors_by: Counter[str] = Counter()
        # the last publishes' lateness behind their departure times and publish_fn durations
        # (seconds), to locate overheads
        self.late_s: deque[float] = deque(maxlen=1024)
        self.publish_s: deque[float] = deque(maxlen=1024)

    @classmethod
    def for_profile(cls, profile: LinkProfile | str, seed: int = 0) -> LinkSender:
        """A sender over a fresh link of ``profile`` (a :class:`LinkProfile` or its name)."""
        if isinstance(profile, str):
            profile = get_profile(profile)
        return cls(EmulatedLink(profile, seed))

    @property
    def published(self) -> int:
        return sum(self.published_by.values())

    @property
    def publish_errors(self) -> int:
        return sum(self.errors_by.values())

    async def send(self, payload: bytes, publish_fn: PublishFn, tag: str = "bev") -> float | None:
        """Schedule ``payload``; its delivery time on ``time.monotonic()``'s clock, or ``None`` if
        lost. ``tag`` names what it is, for the counts (``published_by``, ``errors_by``)."""
        loop = asyncio.get_running_loop()
        deliver_at = self.link.schedule(len(payload), time.monotonic())
        if deliver_at is None:
            return None
        departs_at = self.link.link_free_at  # end of this payload's serialization
        self._queue.put_nowait((departs_at, deliver_at, payload, publish_fn, tag))
        if self._task is None or self._task.done():
            self._task = loop.create_task(self._run(), name="link-sender")
        return deliver_at

    def backlog_s(self, now_s: float | None = None) -> float:
        """Seconds of transmission queued on the link (``now_s`` default: ``time.monotonic()``).

        An RSU drops a frame before publishing when this exceeds one frame period.
        """
        return self.link.backlog_s(time.monotonic() if now_s is None else now_s)

    async def _run(self) -> None:
        while True:
            departs_at, deliver_at, payload, publish_fn, tag = await self._queue.get()
            try:
                await sleep_until(departs_at)
                start = time.monotonic()
                self.late_s.append(start - departs_at)
                departure_us = wall_us()
                stamp = LinkStamp(departure_us, departure_us + max(0, round((deliver_at - start) * 1e6)))
                result = publish_fn(payload, stamp.encode())
                if inspect.isawaitable(result):
                    await result
                self.publish_s.append(time.monotonic() - start)
                self.published_by[tag] += 1
            except asyncio.CancelledError:
                raise
            except Exception:
                self.errors_by[tag] += 1
            finally:
                self._queue.task_done()

    async def drain(self) -> None:
        """Wait until every scheduled payload has been published."""
        await self._queue.join()

    async def aclose(self) -> None:
        """Stop the background task; payloads not published yet are discarded."""
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        while not self._queue.empty():
            self._queue.get_nowait()
            self._queue.task_done()
