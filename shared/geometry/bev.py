"""Bird's-eye-view grids and the transforms between the world, ego and RSU grids.

A grid is a metric rectangle in its own planar frame (x forward, y left), split into
square cells. Tensors over a grid have shape (C, H, W): rows run along x (row 0 is the
front edge), columns along y (column 0 is the left edge), so a BEV image reads like a
map with the driving direction up.

The ego BEV lives in the ego frame; an RSU BEV lives in a frame fixed in the
intersection's world frame (``world_from_grid``), computed once per RSU.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.geometry.pose import Pose


@dataclass(frozen=True)
class BevGrid:
    """front/rear/left/right: extent in metres from the frame origin; resolution: m per cell."""

    front: float = 30.0
    rear: float = 30.0
    left: float = 15.0
    right: float = 15.0
    resolution: float = 0.15

    def __post_init__(self) -> None:
        if min(self.front + self.rear, self.left + self.right) <= 0:
            raise ValueError(f"BEV range must have positive size, got {self}")
        if self.resolution <= 0:
            raise ValueError(f"BEV resolution must be positive, got {self.resolution}")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) cells."""
        return (
            int(round((self.front + self.rear) / self.resolution)),
            int(round((self.left + self.right) / self.resolution)),
        )

    @property
    def x_range(self) -> tuple[float, float]:
        return (-self.rear, self.front)

    @property
    def y_range(self) -> tuple[float, float]:
        return (-self.right, self.left)

    def metric_to_grid(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) metric (x, y) -> (..., 2) continuous (row, col); integers are cell centres."""
        xy = np.asarray(xy, dtype=np.float64)
        row = (self.front - xy[..., 0]) / self.resolution - 0.5
        col = (self.left - xy[..., 1]) / self.resolution - 0.5
        return np.stack([row, col], axis=-1)

    def grid_to_metric(self, rc: np.ndarray) -> np.ndarray:
        """(..., 2) (row, col) -> (..., 2) metric (x, y); inverse of metric_to_grid."""
        rc = np.asarray(rc, dtype=np.float64)
        x = self.front - (rc[..., 0] + 0.5) * self.resolution
        y = self.left - (rc[..., 1] + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) metric -> (...,) bool, inside the range (edges included)."""
        xy = np.asarray(xy, dtype=np.float64)
        return (
            (xy[..., 0] >= -self.rear)
            & (xy[..., 0] <= self.front)
            & (xy[..., 1] >= -self.right)
            & (xy[..., 1] <= self.left)
        )

    def cell_centers(self) -> np.ndarray:
        """(H, W, 2) metric (x, y) of every cell centre."""
        h, w = self.shape
        rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        return self.grid_to_metric(np.stack([rows, cols], axis=-1))

    def normalize(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) metric -> (..., 2) in [0, 1] (x from rear to front, y from right to left).

        The map decoder regresses points in this normalized space.
        """
        xy = np.asarray(xy, dtype=np.float64)
        nx = (xy[..., 0] + self.rear) / (self.front + self.rear)
        ny = (xy[..., 1] + self.right) / (self.left + self.right)
        return np.stack([nx, ny], axis=-1)

    def denormalize(self, nxy: np.ndarray) -> np.ndarray:
        nxy = np.asarray(nxy, dtype=np.float64)
        x = nxy[..., 0] * (self.front + self.rear) - self.rear
        y = nxy[..., 1] * (self.left + self.right) - self.right
        return np.stack([x, y], axis=-1)

    def to_grid_sample(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) metric -> (..., 2) torch ``grid_sample`` coordinates (u along W, v along H),
        in [-1, 1] with align_corners=False."""
        rc = self.metric_to_grid(xy)
        h, w = self.shape
        u = (rc[..., 1] + 0.5) / w * 2.0 - 1.0
        v = (rc[..., 0] + 0.5) / h * 2.0 - 1.0
        return np.stack([u, v], axis=-1)

    def corners(self) -> np.ndarray:
        """(4, 2) metric corners, counter-clockwise from front-left."""
        return np.array(
            [
                [self.front, self.left],
                [-self.rear, self.left],
                [-self.rear, -self.right],
                [self.front, -self.right],
            ]
        )


class BevGridModel(BaseModel):
    """A BevGrid as configs, dataset files and wire headers spell it (metres, metres per cell)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
    front: float
    rear: float
    left: float
    right: float
    resolution: float = Field(gt=0)

    @model_validator(mode="after")
    def _has_area(self) -> Self:
        if self.front + self.rear <= 0 or self.left + self.right <= 0:
            raise ValueError("front + rear and left + right must be positive")
        return self

    def to_grid(self) -> BevGrid:
        return BevGrid(self.front, self.rear, self.left, self.right, self.resolution)

    @classmethod
    def of(cls, grid: BevGrid) -> Self:
        g = grid
        return cls(front=g.front, rear=g.rear, left=g.left, right=g.right, resolution=g.resolution)


def world_to_frame(points_world: np.ndarray, world_from_frame: Pose) -> np.ndarray:
    """(..., 2|3) world points -> the frame whose pose in the world is world_from_frame."""
    return world_from_frame.inverse().transform_points(points_world)


def frame_to_world(points_frame: np.ndarray, world_from_frame: Pose) -> np.ndarray:
    return world_from_frame.transform_points(points_frame)


def warp_grid(
    src: BevGrid, world_from_src: Pose, dst: BevGrid, world_from_dst: Pose
) -> tuple[np.ndarray, np.ndarray]:
    """Where each destination cell centre falls in the source grid.

    Returns (coords (H_dst, W_dst, 2) grid_sample coordinates into the source tensor,
    valid (H_dst, W_dst) bool: the cell lies inside the source range). Used to warp an
    RSU BEV (src, fixed in the world) into the ego BEV (dst) with the relative pose; the
    network's batched torch form is ``shared.model.fusion.RsuWarp.coords``.
    """
    src_from_dst = world_from_src.inverse() @ world_from_dst
    centers_src = src_from_dst.transform_points(dst.cell_centers())
    return src.to_grid_sample(centers_src), src.contains(centers_src)
