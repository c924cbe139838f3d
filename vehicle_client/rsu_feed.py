"""RSU messages as the vehicle sees them: received, validated, matched to its own frames.

A message reaches the newest-frame-wins slot only past the gate (vehicle_client/gate.py: its
envelope, time, RSU, replays and signature, checked in the Zenoh callback); the rest happens on
the loop. Each message's tensor is decoded once and kept in a short per-RSU history, so a
vehicle that runs late still finds the frame matching its capture time. Messages its model
cannot fuse are rejected and counted by reason; every time is wall-clock microseconds.
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from shared.transport.bridge import LatestSlot, Received
from shared.transport.keys import rsu_of_key
from shared.transport.link_arrival import LinkStamp
from shared.wire import BevHeader, Decoded, GridSpec, WireError, decode_message, decode_tensor

HISTORY = 8  # frames kept per RSU
# the largest feature a vehicle fuses: the fp16 range, which every trained RSU message keeps to
# by far; a finite fp32 value past ~1e10 overflows the fusion's norms and turns the whole map
# into NaN, so such a message is rejected, not fused (docs/PROTOCOL.md 7)
MAX_FEATURE = 65504.0


@dataclass(frozen=True)
class RsuFrame:
    """One decoded RSU BEV message."""

    header: BevHeader
    tensor: np.ndarray  # (C' + 1, Hr, Wr) float32; last channel: confidence logit
    nbytes: int
    recv_us: int
    decode_ms: float
    zenoh_us: int = 0  # when Zenoh delivered it (recv_us is later when an ArrivalHold held it)
    stamp: LinkStamp | None = None  # the emulated link's departure / arrival stamp, if honoured

    def link_emulation_ms(self) -> dict[str, float] | None:
        """model: hand-over -> the radio model's delivery; transport: the real Zenoh hop
        (publish -> delivery); hold: Zenoh delivery -> hand-over to the application."""
        if self.stamp is None:
            return None
        return {
            "model_ms": (self.stamp.arrival_us - self.header.send_ts_us) / 1e3,
            "transport_ms": (self.zenoh_us - self.stamp.departure_us) / 1e3,
            "hold_ms": (self.recv_us - self.zenoh_us) / 1e3,
        }

    @property
    def key(self) -> tuple[str, int]:
        return self.header.rsu_id, self.header.seq


class RsuFeed:
    """expected_shape / expected_grid: what this vehicle's model can fuse; others are rejected."""

    def __init__(
        self, slot: LatestSlot[Received], expected_shape: tuple[int, int, int], expected_grid: GridSpec
    ) -> None:
        self.slot = slot
        self.expected_shape, self.expected_grid = list(expected_shape), expected_grid
        self.history: dict[str, deque[RsuFrame]] = {}
        self.rejected: Counter[str] = Counter()
        self.received = 0
        self.bytes: list[int] = []  # every message that reached the vehicle, accepted or not
        self.accepted: set[tuple[str, int]] = set()
        self.used: set[tuple[str, int]] = set()

    def drain(self) -> None:
        """Decode whatever arrived since the last call."""
        for item in self.slot.take_all().values():
            self.ingest(item)

    def ingest(self, item: Received) -> None:
        self.received += 1
        self.bytes.append(len(item.payload))
        frame = self.decode(item)
        if frame is not None:
            self.accepted.add(frame.key)
            self.history.setdefault(frame.header.rsu_id, deque(maxlen=HISTORY)).append(frame)

    def decode(self, item: Received) -> RsuFrame | None:
        start = time.perf_counter()
        try:
            msg = decoded_from_rsu(item, "bev")  # signature, time, replays: checked by the gate
            header: BevHeader = msg.header  # type: ignore[assignment]
            if header.shape != self.expected_shape or header.grid != self.expected_grid:
                raise WireError(
                    "bad_shape", f"tensor {header.shape} on {header.grid} is not what the model fuses"
                )
            tensor = decode_tensor(msg.payload, header.codec, header.shape)
            largest = float(np.abs(tensor).max())
            if largest > MAX_FEATURE:
                why = f"a feature of magnitude {largest:.3g} exceeds {MAX_FEATURE:g}, the most it fuses"
                raise WireError("bad_values", why)
        except WireError as exc:
            self.rejected[exc.reason] += 1
            return None
        except ValueError:
            self.rejected["bad_key"] += 1
            return None
        decode_ms = (time.perf_counter() - start) * 1e3
        return RsuFrame(header, tensor, len(item.payload), item.recv_us, decode_ms, item.zenoh_us, item.stamp)

    def candidates(self, ego_xy: np.ndarray | None, alive: set[str] | None) -> list[RsuFrame]:
        """Frames of live RSUs whose grid holds the ego."""
        self.drain()
        out = []
        for rsu_id, frames in self.history.items():
            if alive is not None and rsu_id not in alive:
                continue
            out += [f for f in frames if ego_xy is None or in_range(f.header, ego_xy)]
        return out

    def best(
        self,
        ego_us: int,
        staleness_ms: float,
        window_ms: float | None,
        ego_xy: np.ndarray | None = None,
        alive: set[str] | None = None,
        mark: bool = True,
    ) -> tuple[RsuFrame | None, bool]:
        """The RSU frame to fuse with an ego frame captured at ego_us: (frame or None, whether the
        only frames there were too old).

        sync (window_ms given): the frame captured closest to ego_us within the window;
        async: the newest frame not older than staleness_ms. mark: count the frame as used.
        """
        frames = self.candidates(ego_xy, alive)
        ages = [(ego_us - f.header.capture_ts_us) / 1e3 for f in frames]
        if window_ms is not None:
            matching = [(abs(a), f) for a, f in zip(ages, frames, strict=True) if abs(a) <= window_ms]
            best = min(matching, key=lambda m: m[0])[1] if matching else None
        else:
            fresh = [f for a, f in zip(ages, frames, strict=True) if -1e3 <= a <= staleness_ms]
            best = max(fresh, key=lambda f: f.header.capture_ts_us) if fresh else None
        if best is not None and mark:
            self.used.add(best.key)
        return best, best is None and bool(frames)

    async def wait_for_match(
        self,
        ego_us: int,
        window_ms: float,
        deadline_s: float,
        ego_xy: np.ndarray | None,
        alive: set[str] | None,
    ) -> None:
        """Sync mode: return once a frame within the window is here, at the deadline, or at once
        when no live RSU covering the ego could still send one."""
        loop = asyncio.get_running_loop()
        end = loop.time() + deadline_s
        while loop.time() < end:
            if alive is not None and not alive:
                return
            frames = self.candidates(ego_xy, alive)
            if self.best(ego_us, float("inf"), window_ms, ego_xy, alive, mark=False)[0] is not None:
                return
            newest = max((f.header.capture_ts_us for f in frames), default=None)
            if newest is not None and (newest - ego_us) / 1e3 > window_ms:
                return  # the RSU is already past this frame: its match was lost
            try:
                self.ingest(await asyncio.wait_for(self.slot.get(), timeout=max(0.0, end - loop.time())))
            except TimeoutError:
                return

    def stale_count(self) -> int:
        """Accepted messages that were never fused (too old or superseded), plus overwritten ones."""
        return len(self.accepted - self.used) + self.slot.dropped_stale


def decoded_from_rsu(item: Received, kind: str) -> Decoded:
    """A received sample -> its message, which must be of ``kind`` and name the RSU whose key it
    came on; raises WireError with the reason, or ValueError for a key that is not a V2I key."""
    return checked_from_rsu(decode_message(item.payload), item.key, kind)


def checked_from_rsu(msg: Decoded, key: str, kind: str) -> Decoded:
    """``msg``, if it is of ``kind`` and names the RSU of ``key`` (the key it came on); raises
    WireError with the reason, or ValueError for a key that is not a V2I key."""
    if msg.type != kind:
        raise WireError("bad_type", f"expected a {kind} message, got {msg.type}")
    _, key_rsu, _ = rsu_of_key(key)
    rsu_id = msg.header.rsu_id  # type: ignore[union-attr]
    if key_rsu != rsu_id:
        raise WireError("bad_header", f"rsu_id {rsu_id} published on {key}")
    return msg


def in_range(header: BevHeader, ego_xy: np.ndarray) -> bool:
    """Whether the ego position lies inside the RSU's BEV grid."""
    local = header.world_from_grid.to_pose().inverse().transform_points(np.asarray(ego_xy, dtype=float)[:2])
    return bool(header.grid.to_grid().contains(local))
