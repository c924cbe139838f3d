"""Radio link emulation: the pure schedule model, and LinkSender on a real asyncio loop."""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from shared.transport.link import (
    IDEAL,
    PROFILES,
    EmulatedLink,
    LinkProfile,
    LinkSender,
    get_profile,
)
from shared.transport.link_arrival import LinkStamp, wall_us

FLAT_6MBPS = LinkProfile(name="flat", bandwidth_mbps=6.0)


def test_serialization_delay_is_bytes_over_bandwidth() -> None:
    link = EmulatedLink(FLAT_6MBPS, seed=0)
    assert link.schedule(75_000, now_s=10.0) == pytest.approx(10.0 + 75_000 * 8 / 6e6)  # 0.1 s


def test_back_to_back_messages_queue_fifo() -> None:
    link = EmulatedLink(FLAT_6MBPS, seed=0)
    one = 75_000 * 8 / 6e6
    times = [link.schedule(75_000, now_s=0.0) for _ in range(3)]
    assert times == pytest.approx([one, 2 * one, 3 * one])
    assert link.backlog_s(0.0) == pytest.approx(3 * one)
    assert link.backlog_s(1.0) == 0.0
    # After the queue drained, a message starts at once again.
    assert link.schedule(75_000, now_s=1.0) == pytest.approx(1.0 + one)


def test_latency_is_added_after_serialization() -> None:
    profile = LinkProfile(name="lat", bandwidth_mbps=8.0, latency_ms=15.0)
    link = EmulatedLink(profile, seed=0)
    assert link.schedule(1000, now_s=2.0) == pytest.approx(2.0 + 1000 * 8 / 8e6 + 0.015)
    # Latency is propagation, not link occupancy: the next message is not held by it.
    assert link.link_free_at == pytest.approx(2.0 + 1000 * 8 / 8e6)


def test_ideal_profile_delivers_immediately() -> None:
    link = EmulatedLink(IDEAL, seed=3)
    for i in range(100):
        assert link.schedule(1_000_000, now_s=float(i)) == float(i)
    assert link.backlog_s(99.0) == 0.0
    assert link.lost == 0


def test_fragment_count_uses_geonetworking_mtu() -> None:
    assert IDEAL.mtu_bytes == 1398
    assert IDEAL.fragments(0) == 1
    assert IDEAL.fragments(1398) == 1
    assert IDEAL.fragments(1399) == 2
    assert IDEAL.fragments(300_000) == 215


def test_loss_per_fragment_matches_binomial_rate() -> None:
    profile = LinkProfile(name="lossy", loss=0.01)
    expected = 1 - 0.99**215  # ~0.885 for a 300 KB message
    trials = 4000
    lost = sum(EmulatedLink(profile, seed=s).schedule(300_000, 0.0) is None for s in range(trials))
    # 4 standard deviations of a binomial proportion: ~0.02.
    tol = 4 * math.sqrt(expected * (1 - expected) / trials)
    assert abs(lost / trials - expected) < tol


def test_small_messages_rarely_lost() -> None:
    link = EmulatedLink(LinkProfile(name="lossy", loss=0.01), seed=1)
    lost = sum(link.schedule(200, float(i)) is None for i in range(5000))
    assert 20 < lost < 90  # one fragment: 1% of 5000 = 50
    assert link.lost == lost


def test_lost_message_still_occupies_the_link() -> None:
    profile = LinkProfile(name="always-lost", bandwidth_mbps=8.0, loss=0.999999)
    link = EmulatedLink(profile, seed=0)
    assert link.schedule(100_000, 0.0) is None
    assert link.backlog_s(0.0) == pytest.approx(0.1)


def test_jitter_never_reorders_and_never_goes_below_latency() -> None:
    profile = LinkProfile(name="jittery", bandwidth_mbps=100.0, latency_ms=10.0, jitter_ms=20.0)
    link = EmulatedLink(profile, seed=7)
    now, prev, spread = 0.0, -math.inf, set()
    for _ in range(2000):
        now += 0.001
        t = link.schedule(1000, now)
        assert t is not None
        assert t >= prev
        assert t >= link.link_free_at + 0.010 - 1e-12
        spread.add(round(t - now, 4))
        prev = t
    assert len(spread) > 100  # jitter did vary the delay


def test_same_seed_same_outcome_other_seed_differs() -> None:
    profile = get_profile("dsrc-6mbps")

    def run(seed: int) -> list[float | None]:
        link = EmulatedLink(profile, seed)
        return [link.schedule(n, i * 0.1) for i, n in enumerate([300, 30_000, 300_000] * 30)]

    assert run(5) == run(5)
    assert run(5) != run(6)


def test_profiles_are_documented_and_sane() -> None:
    assert {"ideal", "dsrc-6mbps", "dsrc-27mbps", "cv2x", "lte", "5g"} <= set(PROFILES)
    assert PROFILES["dsrc-6mbps"].bandwidth_mbps == 6.0
    assert PROFILES["cv2x"].latency_ms == 15.0
    assert PROFILES["5g"].latency_ms == 23.5
    with pytest.raises(ValueError, match="unknown link profile 'wifi'"):
        get_profile("wifi")
    with pytest.raises(ValueError):
        LinkProfile(name="bad", loss=1.0)


def test_sender_publishes_at_departure_with_the_delivery_stamp() -> None:
    # 300 ms of latency: publishing at the delivery time instead of the departure would be
    # far outside the tolerance below
    profile = LinkProfile(name="slow", bandwidth_mbps=8.0, latency_ms=300.0)

    async def main() -> tuple[list[tuple[float, bytes, LinkStamp]], list[float], float, LinkSender, int]:
        sender = LinkSender.for_profile(profile)
        got: list[tuple[float, bytes, LinkStamp]] = []
        t0, wall0 = time.monotonic(), wall_us()

        def publish(payload: bytes, attachment: bytes) -> None:
            stamp = LinkStamp.decode(attachment)
            assert stamp is not None
            got.append((time.monotonic(), payload, stamp))

        due = [await sender.send(bytes([i]) * 10_000, publish) for i in range(3)]
        backlog = sender.backlog_s()
        await asyncio.wait_for(sender.drain(), 2.0)
        await sender.aclose()
        due_s = [d - t0 for d in due if d is not None]
        return [(t - t0, b, st) for t, b, st in got], due_s, backlog, sender, wall0

    got, due, backlog, sender, wall0 = asyncio.run(main())
    assert [b[0] for _, b, _ in got] == [0, 1, 2]
    # 10 kB at 8 Mbit/s = 10 ms each: they leave the radio at 10, 20, 30 ms and, 300 ms of
    # latency later, arrive at 310, 320, 330 ms.
    assert due == pytest.approx([0.31, 0.32, 0.33], abs=0.002)
    assert backlog == pytest.approx(0.03, abs=0.002)
    for (t, _, stamp), departs, d in zip(got, [0.01, 0.02, 0.03], due, strict=True):
        assert departs - 1e-4 <= t < d - 0.1  # published when sent, well before the delivery
        assert (stamp.departure_us - wall0) / 1e6 == pytest.approx(t, abs=0.003)
        assert (stamp.arrival_us - wall0) / 1e6 == pytest.approx(d, abs=0.003)  # stamped with the delivery
    assert sender.published == 3 and sender.publish_errors == 0
    assert len(sender.late_s) == len(sender.publish_s) == 3 and min(sender.late_s) >= 0


def test_sender_drops_lost_payloads_and_survives_publish_errors() -> None:
    async def main() -> tuple[list[float | None], LinkSender, list[bytes]]:
        sender = LinkSender.for_profile(LinkProfile(name="lossy", loss=0.5), seed=2)
        got: list[bytes] = []

        def publish(b: bytes, _stamp: bytes) -> None:
            if b == b"boom":
                raise RuntimeError("publish failed")
            got.append(b)

        due = [await sender.send(b"boom" if i == 0 else b"x%d" % i, publish) for i in range(20)]
        await asyncio.wait_for(sender.drain(), 2.0)
        await sender.aclose()
        return due, sender, got

    due, sender, got = asyncio.run(main())
    delivered = [i for i, d in enumerate(due) if d is not None]
    assert 0 < len(delivered) < 20
    expected = [b"x%d" % i for i in delivered if i != 0]
    assert got == expected
    assert sender.published == len(expected)
    assert sender.publish_errors == (1 if 0 in delivered else 0)
