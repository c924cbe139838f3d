"""What a vehicle process is told to do, validated once at start."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class VehicleConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    data: Path = Field(description="dataset folder to replay")
    checkpoint: Path
    sequence: str | None = Field(None, description="drive to replay (default: the first one)")
    split: str | None = None
    region: str = "demo"
    zenoh_config: Path | None = None
    connect: list[str] | None = None
    sync: Literal["sync", "async"] = "sync"
    match_window_ms: float = Field(
        60.0, gt=0, description="sync: |RSU capture - ego capture| that counts as a match"
    )
    deadline_ms: float = Field(300.0, ge=0, description="sync: how long a frame waits for its RSU frame")
    staleness_ms: float = Field(600.0, gt=0, description="RSU features older than this are not fused")
    use_rsu: bool = Field(True, description="False: vehicle-only (subscribe to nothing)")
    speed: float = Field(1.0, ge=0, description="1 = recorded rate, 0 = as fast as possible")
    start_wall_us: int | None = None
    out: Path = Field(Path("vehicle_out"), description="frames.jsonl, map.geojson, report.json go here")
    report: Path | None = None
    threads: int = Field(1, ge=1, description="torch threads")
    show_score: float = Field(0.3, ge=0, le=1, description="GeoJSON keeps elements above this score")
