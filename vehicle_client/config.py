"""What a vehicle process is told to do, validated once at start."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from shared.data.viz import SHOW_SCORE
from shared.node import NodeConfig


class VehicleConfig(NodeConfig):
    sync: Literal["sync", "async"] = "sync"
    match_window_ms: float = Field(
        60.0, gt=0, description="sync: |RSU capture - ego capture| that counts as a match (drive time)"
    )
    deadline_ms: float = Field(300.0, ge=0, description="sync: how long a frame waits for its RSU frame")
    staleness_ms: float = Field(
        600.0, gt=0, description="RSU features older than this are not fused (drive time)"
    )
    use_rsu: bool = Field(True, description="False: vehicle-only (subscribe to nothing)")
    link_stamps: bool = Field(
        True, description="hold RSU messages until their emulated-link arrival stamp (one host only)"
    )
    out: Path = Field(Path("vehicle_out"), description="frames.jsonl, map.geojson, report.json go here")
    report: Path | None = None
    # the pictures' threshold: about as many elements a frame as the GT has (shared/data/viz.py says why)
    show_score: float = Field(SHOW_SCORE, ge=0, le=1, description="GeoJSON keeps elements above this score")
    trust_store: Path | None = Field(
        None, description="the RSU keys it trusts (deploy/trust-store.example.yaml): it fuses what they sign"
    )
    # C2C-CC's acceptance window for periodic messages; a message outside it never enters the mailbox
    future_ms: float = Field(40.0, ge=0, le=60_000, description="refuse RSU messages stamped further ahead")
    max_age_ms: float = Field(2000.0, gt=0, le=600_000, description="refuse RSU messages older on arrival")
    allow_unsigned: bool = Field(False, description="fuse unsigned messages too (a testbed without keys)")
    tile_max_age_s: float = Field(
        10.0, gt=0, le=3600, description="RSU ground tiles older than this are not read (markings are static)"
    )
