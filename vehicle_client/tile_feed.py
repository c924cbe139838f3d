"""RSU ground tiles as the vehicle sees them: received, validated, the newest kept per RSU.

A tile (shared/pipeline/ground_tile.py) is the RSU cameras' view of the road surface; the vehicle's
refiner reads strips across its elements from it. The markings it shows are static, so a tile
serves every frame until a newer one comes, up to ``max_age_s``. Bad messages are rejected and
counted by reason, as the BEV feed does; times are wall-clock microseconds.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import torch

from shared.geometry import Pose
from shared.pipeline.ground_tile import TileView
from shared.transport.bridge import LatestSlot, Received
from shared.wire import GridSpec, TileHeader, WireError, decode_tile
from vehicle_client.rsu_feed import decoded_from_rsu


@dataclass(frozen=True)
class HeldTile:
    header: TileHeader
    tile: torch.Tensor  # (Ht, Wt) uint8
    world_from_grid: Pose


class TileFeed:
    """expected_grid: the tile cells this vehicle's refiner was fitted on; others are rejected."""

    def __init__(self, slot: LatestSlot[Received], expected_grid: GridSpec, max_age_s: float) -> None:
        self.slot, self.expected_grid, self.max_age_us = slot, expected_grid, int(max_age_s * 1e6)
        self.held: dict[str, HeldTile] = {}
        self.rejected: Counter[str] = Counter()
        self.received = 0
        self.bytes = 0
        self.used = 0  # frames whose refiner read a tile

    def drain(self) -> None:
        """Decode whatever arrived since the last call."""
        for item in self.slot.take_all().values():
            self.ingest(item)

    def ingest(self, item: Received) -> None:
        self.received += 1
        self.bytes += len(item.payload)
        try:
            held = self.decode(item)
        except WireError as exc:
            self.rejected[exc.reason] += 1
            return
        except ValueError:  # the key is not a V2I key
            self.rejected["bad_key"] += 1
            return
        current = self.held.get(held.header.rsu_id)
        if current is not None and held.header.capture_ts_us <= current.header.capture_ts_us:
            self.rejected["not_newer"] += 1  # a copy, or an older tile overtaken by a newer one
            return
        self.held[held.header.rsu_id] = held

    def decode(self, item: Received) -> HeldTile:
        msg = decoded_from_rsu(item, "tile")  # signature, time, replays: checked by the gate
        header: TileHeader = msg.header  # type: ignore[assignment]
        if header.grid != self.expected_grid:
            raise WireError("bad_shape", f"tile on {header.grid} is not the grid the refiner reads")
        tile = decode_tile(msg.payload, header.grid.to_grid().shape)
        return HeldTile(header, torch.from_numpy(tile), header.world_from_grid.to_pose())

    def view(self, ego_us: int, world_from_ego: Pose, rsu_id: str | None) -> TileView | None:
        """The tile the refiner reads in a frame captured at ``ego_us`` that fuses ``rsu_id``'s
        features: that RSU's newest, if it is not older than max_age_s. None without one, and in
        a frame that fuses no RSU, as the refiner was fitted and is evaluated (link down: no tile)."""
        self.drain()
        held = self.held.get(rsu_id) if rsu_id is not None else None
        # a tile up to a second "ahead" comes from an RSU whose clock runs a little ahead
        if held is None or not -1e6 <= ego_us - held.header.capture_ts_us <= self.max_age_us:
            return None
        self.used += 1
        grid_from_ego = (held.world_from_grid.inverse() @ world_from_ego).as_matrix()
        return TileView(held.tile, held.header.grid.to_grid(), torch.from_numpy(grid_from_ego).float())

    def counts(self) -> dict:
        return {
            "received": self.received + self.slot.dropped_stale + self.slot.rejected,
            "used": self.used,
            "rejected": dict(self.rejected + self.slot.rejected_by),
            "bytes": self.bytes,
        }
