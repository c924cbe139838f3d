"""What an RSU process is told to do, validated once at start."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import Field

from shared.node import NodeConfig
from shared.transport.keys import chunk_field
from shared.transport.link import LinkName
from shared.wire import DEFAULT_CODEC, CodecSpec


class RsuConfig(NodeConfig):
    rsu_id: Annotated[str, chunk_field("rsu_id")] | None = Field(
        None, description="default: the dataset's RSU id of the intersection"
    )
    codec: CodecSpec = DEFAULT_CODEC
    link: LinkName = Field("ideal", description="named link profile (see shared.transport.link)")
    link_loss: float | None = Field(
        None, ge=0, lt=1, description="per-fragment loss overriding the profile's (a fault to inject)"
    )
    blackout: tuple[Annotated[float, Field(ge=0)], Annotated[float, Field(gt=0)]] | None = Field(
        None, description="(start, duration) in seconds of the drive: the link carries nothing then"
    )
    stats: Path | None = Field(None, description="write stage timings and counters here at exit")
    heartbeat_s: float = Field(
        1.0, gt=0, le=3600, description="period of the status heartbeat, sent whether or not frames flow"
    )
    tile_every_s: float = Field(
        1.0,
        ge=0,
        le=3600,
        description="seconds between ground tiles (shared/pipeline/ground_tile.py); 0: none",
    )
    tile_m: float | None = Field(
        None, gt=0, le=5, description="tile cells, metres (default: what the checkpoint's refiners read)"
    )
    seed: int = 0
    key: Path | None = Field(
        None, description="PEM private key that signs every message (v2i keys generate); None: unsigned"
    )
