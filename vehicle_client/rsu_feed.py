"""RSU messages as the vehicle sees them: received, validated, matched to its own frames.

Zenoh callbacks only hand bytes to a newest-frame-wins slot; everything else happens on the
loop. Each message is decoded once; bad ones are rejected and counted by reason.
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from shared.transport.bridge import LatestSlot, Received
from shared.transport.keys import rsu_of_key
from shared.wire import BevHeader, WireError, decode_message, decode_tensor


@dataclass(frozen=True)
class RsuFrame:
    """One decoded RSU BEV message."""

    header: BevHeader
    tensor: np.ndarray  # (C' + 1, Hr, Wr) float32; last channel: confidence logit
    nbytes: int
    recv_us: int
    decode_ms: float


class RsuFeed:
    def __init__(self, slot: LatestSlot[Received]) -> None:
        self.slot = slot
        self.latest: dict[str, RsuFrame] = {}
        self.rejected: Counter[str] = Counter()
        self.received = 0
        self.bytes: list[int] = []

    def drain(self) -> None:
        """Decode whatever arrived since the last call (only the newest per RSU survives the slot)."""
        for item in self.slot.take_all().values():
            self.ingest(item)

    def ingest(self, item: Received) -> None:
        self.received += 1
        frame = self.decode(item)
        if frame is not None:
            self.bytes.append(frame.nbytes)
            self.latest[frame.header.rsu_id] = frame

    def decode(self, item: Received) -> RsuFrame | None:
        start = time.perf_counter()
        try:
            msg = decode_message(item.payload)
            if msg.type != "bev":
                raise WireError("bad_type", f"expected a bev message, got {msg.type}")
            header: BevHeader = msg.header  # type: ignore[assignment]
            _, key_rsu, _ = rsu_of_key(item.key)
            if key_rsu != header.rsu_id:
                raise WireError("bad_header", f"rsu_id {header.rsu_id} published on {item.key}")
            tensor = decode_tensor(msg.payload, header.codec, header.shape)
        except WireError as exc:
            self.rejected[exc.reason] += 1
            return None
        except ValueError:
            self.rejected["bad_key"] += 1
            return None
        return RsuFrame(header, tensor, len(item.payload), item.recv_us, (time.perf_counter() - start) * 1e3)

    def best(
        self,
        ego_ts_us: int,
        staleness_ms: float,
        window_ms: float | None,
        ego_xy: np.ndarray | None = None,
        alive: set[str] | None = None,
    ) -> tuple[RsuFrame | None, bool]:
        """The freshest usable RSU frame for an ego frame: (frame or None, whether one was too old).

        window_ms (sync mode): the capture must be within that of the ego capture.
        ego_xy: the ego position in the world; RSUs whose grid does not contain it are out of range.
        alive: RSU ids whose liveliness token is up; a gone RSU's last frame is not used.
        """
        self.drain()
        best, stale = None, False
        for frame in self.latest.values():
            if ego_xy is not None and not in_range(frame.header, ego_xy):
                continue
            if alive is not None and frame.header.rsu_id not in alive:
                continue
            age_ms = (ego_ts_us - frame.header.capture_ts_us) / 1e3
            if age_ms > staleness_ms or (window_ms is not None and abs(age_ms) > window_ms):
                stale = stale or age_ms > 0
                continue
            if best is None or frame.header.capture_ts_us > best.header.capture_ts_us:
                best = frame
        return best, stale

    async def wait_for_match(
        self, ego_ts_us: int, window_ms: float, deadline_s: float, ego_xy: np.ndarray | None = None
    ) -> None:
        """Sync mode: return once a frame within the window is here, or at the deadline."""
        loop = asyncio.get_running_loop()
        end = loop.time() + deadline_s
        while loop.time() < end:
            if self.best(ego_ts_us, float("inf"), window_ms, ego_xy)[0] is not None:
                return
            try:
                self.ingest(await asyncio.wait_for(self.slot.get(), timeout=max(0.0, end - loop.time())))
            except TimeoutError:
                return


def in_range(header: BevHeader, ego_xy: np.ndarray) -> bool:
    """Whether the ego position lies inside the RSU's BEV grid."""
    local = header.world_from_grid.to_pose().inverse().transform_points(np.asarray(ego_xy, dtype=float)[:2])
    return bool(header.grid.to_grid().contains(local))
