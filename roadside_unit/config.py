"""What an RSU process is told to do, validated once at start."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from shared.wire import CodecSpec


class RsuConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    data: Path = Field(description="dataset folder to replay")
    checkpoint: Path
    sequence: str | None = Field(None, description="drive to replay (default: the first one)")
    split: str | None = None
    region: str = "demo"
    rsu_id: str | None = Field(None, description="default: the dataset's RSU id of the intersection")
    zenoh_config: Path | None = None
    connect: list[str] | None = None
    codec: CodecSpec = CodecSpec()
    link: str = Field("ideal", description="named link profile (see shared.transport.link)")
    speed: float = Field(1.0, ge=0, description="1 = recorded rate, 0 = as fast as possible")
    start_wall_us: int | None = Field(None, description="shared replay start; default: now")
    stats: Path | None = Field(None, description="write stage timings and counters here at exit")
    threads: int = Field(1, ge=1, description="torch threads")
    seed: int = 0
