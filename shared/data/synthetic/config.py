"""Typed generator configuration with named presets.

``tiny`` trains on 2 CPU cores; ``paper`` matches the V2I-HD benchmark's scale
(28 intersections, 10669 train / 4585 val samples, 1920x1080 images).
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.data.synthetic.traffic import APPROACH_M
from shared.geometry import BevGrid
from shared.io import read_yaml_mapping


class ImageSize(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    width: int = Field(gt=15)
    height: int = Field(gt=15)


class GeneratorConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = 0
    intersections: int = Field(28, ge=2, description="distinct intersections")
    val_intersections: int = Field(8, ge=1, description="held out for val (geographic split)")
    train_samples: int = Field(10669, ge=1)
    val_samples: int = Field(4585, ge=1)
    frames_per_sequence: int = Field(50, ge=1, description="samples kept per ego drive")
    frame_stride: int = Field(1, ge=1, description="keep every k-th 10 Hz frame")
    front_image: ImageSize = ImageSize(width=1920, height=1080)
    rsu_image: ImageSize = ImageSize(width=1920, height=1080)
    front_hfov_deg: float = Field(70.0, gt=10, lt=170)
    texture_m_per_px: float = Field(0.05, gt=0, description="ground texture resolution")
    jpeg_quality: int = Field(92, ge=10, le=100)
    other_vehicles: tuple[int, int] = (4, 12)
    lead_truck_probability: float = Field(0.5, ge=0, le=1)
    ego_start_m: tuple[float, float] = Field(
        (10.0, 45.0), description="how far before its stop line an ego drive starts, metres (min, max)"
    )
    bev_front: float = 30.0
    bev_rear: float = 30.0
    bev_left: float = 15.0
    bev_right: float = 15.0
    bev_resolution: float = 0.15

    @model_validator(mode="after")
    def _check(self) -> GeneratorConfig:
        lo, hi = self.ego_start_m
        if not 0.0 <= lo <= hi <= APPROACH_M:
            raise ValueError(
                f"ego_start_m must be 0 <= min <= max <= {APPROACH_M:g} (a route's approach), got {lo}, {hi}"
            )
        if self.val_intersections >= self.intersections:
            raise ValueError(
                f"val_intersections ({self.val_intersections}) must be < intersections ({self.intersections})"
            )
        return self

    @property
    def bev(self) -> BevGrid:
        return BevGrid(self.bev_front, self.bev_rear, self.bev_left, self.bev_right, self.bev_resolution)


PRESETS: dict[str, dict] = {
    "paper": {},
    "tiny": {
        "intersections": 28,
        "val_intersections": 8,
        "train_samples": 1600,
        "val_samples": 400,
        "frames_per_sequence": 8,
        "frame_stride": 5,
        "front_image": {"width": 320, "height": 180},
        "rsu_image": {"width": 320, "height": 180},
        "texture_m_per_px": 0.1,
        "jpeg_quality": 90,
        "other_vehicles": (3, 8),
    },
}
PRESETS["demo"] = {
    **PRESETS["tiny"],
    "intersections": 4,
    "val_intersections": 1,
    "train_samples": 24,
    "val_samples": 8,
}


def load_config(preset: str = "tiny", path: Path | None = None, **overrides: object) -> GeneratorConfig:
    """A preset, updated by a YAML file's keys, then by explicit overrides (None values ignored)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset '{preset}', expected one of {sorted(PRESETS)}")
    values = dict(PRESETS[preset])
    if path is not None:
        values.update(read_yaml_mapping(Path(path), "generator settings"))
    values.update({k: v for k, v in overrides.items() if v is not None})
    return GeneratorConfig(**values)
