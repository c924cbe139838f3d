"""The on-disk dataset format (docs/DATASET.md), as pydantic schemas validated at the edge.

Layout of a dataset folder:
    index.json                 IndexFile: BEV range, intersections, RSU grids, sample list
    maps/<intersection>.json   MapFile: the world-frame vector map of one intersection
    samples/<token>.json       SampleFile: one cooperative frame
    images/<token>_<cam>.jpg   camera images
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.geometry import PinholeCamera, Pose
from shared.geometry.bev import BevGridModel
from shared.io import first_error, read_text
from shared.map_elements import MapClass, MapElement

FORMAT_NAME = "v2i-hd-dataset"
FORMAT_VERSION = 1

Finite = Annotated[float, Field(allow_inf_nan=False)]  # JSON's NaN / Infinity are refused
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Mat3 = Annotated[list[Vec3], Field(min_length=3, max_length=3)]
M = TypeVar("M", bound=BaseModel)
Point = Annotated[list[Finite], Field(min_length=2, max_length=3)]


class DatasetError(Exception):
    """A dataset file is missing, unreadable or impossible; the message names the file."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PoseModel(Strict):
    rotation: Mat3
    translation: Vec3

    @model_validator(mode="after")
    def _rigid(self) -> PoseModel:
        if not self.to_pose().is_valid():
            raise ValueError("rotation is not orthonormal with determinant +1")
        return self

    def to_pose(self) -> Pose:
        return Pose(self.rotation, self.translation)

    @staticmethod
    def of(pose: Pose) -> PoseModel:
        return PoseModel(**pose.to_dict())


GridModel = BevGridModel


class CameraModel(Strict):
    name: str
    image: str
    timestamp_us: int
    width: int
    height: int
    intrinsics: Mat3


class FrontCameraModel(CameraModel):
    camera_from_ego: PoseModel


class RoadsideCameraModel(CameraModel):
    rsu_id: str
    camera_from_world: PoseModel


class ElementModel(Strict):
    cls: MapClass
    pts: Annotated[list[Point], Field(min_length=2)]

    @model_validator(mode="after")
    def _one_point_size(self) -> ElementModel:
        if len({len(p) for p in self.pts}) > 1:
            raise ValueError("points mix [x, y] and [x, y, z]")
        return self

    def to_element(self) -> MapElement:
        return MapElement(self.cls, self.pts)


class SampleFile(Strict):
    token: str
    intersection: str
    sequence: str
    frame: int
    split: str
    ego_pose: PoseModel = Field(description="world_from_ego at the front camera's capture time")
    front: FrontCameraModel
    roadside: list[RoadsideCameraModel]
    gt: list[ElementModel] = Field(description="ego frame, clipped to the index's BEV range")


class RsuModel(Strict):
    rsu_id: str
    grid: GridModel
    world_from_grid: PoseModel


class IntersectionModel(Strict):
    id: str
    split: str
    map: str
    rsus: list[RsuModel]


class SampleRef(Strict):
    token: str
    split: str
    path: str


class IndexFile(Strict):
    format: Literal["v2i-hd-dataset"] = FORMAT_NAME
    version: Literal[1] = FORMAT_VERSION
    source: str = Field(description="what made the data: 'synthetic' or 'dair-v2x'")
    generator: dict = Field(default_factory=dict, description="generator config and seed, for reproduction")
    bev: GridModel
    intersections: list[IntersectionModel]
    samples: list[SampleRef]


class MapFile(Strict):
    intersection: str
    elements: list[ElementModel]


def camera_of(model: CameraModel, camera_from_world: Pose) -> PinholeCamera:
    return PinholeCamera(model.intrinsics, camera_from_world, model.width, model.height)


def read_model(path: Path, schema: type[M]) -> M:
    """Parse and validate one JSON file; any problem becomes a one-line DatasetError naming it."""
    text = read_text(path, DatasetError)
    try:
        return schema.model_validate_json(text)
    except ValidationError as exc:
        where, msg, err = first_error(exc)
        if err["type"] == "json_invalid":
            raise DatasetError(f"{path}: corrupt JSON ({msg})") from None
        raise DatasetError(f"{path}: field '{where}': {msg} ({schema.__name__} expected)") from None
