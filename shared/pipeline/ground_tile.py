"""The RSU's ground tile: its cameras' view of the road surface as one grey image over its grid.

The refiner (shared/pipeline/strip_refiner.py) places each decoded element's points from images of the
ground. The vehicle's front camera sees a crossing 25 m ahead at about 1.5 m of depth per pixel;
the RSU's cameras look down on it from the pole. The RSU renders what its cameras see of the
ground plane onto a fine grid fixed in its intersection frame (the RSU grid's extent, cells of
``tile_m``), once per frame or less often, and the vehicle reads strips across its elements from
it. Painted markings are static and lie on the ground plane, where this projection is exact.

The tile is uint8 so that what is fitted is what crosses the link: 0 where no RSU camera sees
the cell, else the grey level the nearest camera that sees it gives, clamped to 1..255.
Shapes: RSU cameras Nr, tile cells (Ht, Wt), elements E, points P, offsets T.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import torch
import torch.nn.functional as F
from torch import Tensor

from shared.geometry import BevGrid
from shared.model.inputs import MEAN, STD
from shared.model.projection import project_points, sanitize_cameras, to_sample_grid

GREY = torch.tensor([0.299, 0.587, 0.114])  # ITU-R BT.601 luma weights of R, G, B


def tile_grid(rsu_grid: BevGrid, tile_m: float) -> BevGrid:
    """The tile's cells: the RSU grid's extent at ``tile_m`` metres a cell."""
    return BevGrid(rsu_grid.front, rsu_grid.rear, rsu_grid.left, rsu_grid.right, tile_m)


def cell_centres(grid: BevGrid) -> Tensor:
    """(Ht * Wt, 3) grid-frame ground points (z = 0), row-major: the centre of every cell."""
    xy = torch.from_numpy(grid.cell_centers().reshape(-1, 2)).float()
    return torch.cat([xy, xy.new_zeros(len(xy), 1)], dim=1)


class TileRenderer:
    """One RSU's calibration (``rsu_inputs``: intrinsics (Nr, 3, 3) for the (H, W) input,
    cam_from_grid (Nr, 4, 4), cam_mask (Nr,) bool) and the tile's cells -> renders its tiles.

    An RSU's cameras are fixed, so where each cell lands in which camera is worked out once: each
    cell is read from the nearest camera that sees it (the ground a pixel spans grows with the
    range, and an average with a far camera's grazing view would blur the near camera's sharp one).
    """

    def __init__(
        self,
        intrinsics: Tensor,
        cam_from_grid: Tensor,
        cam_mask: Tensor,
        grid: BevGrid,
        image_size: tuple[int, int],
    ) -> None:
        self.grid, self.image_size = grid, image_size
        self.calibration = (intrinsics, cam_from_grid, cam_mask)
        k, pose = sanitize_cameras(intrinsics[None].float(), cam_from_grid[None].float(), cam_mask[None])
        points = cell_centres(grid).to(intrinsics.device)
        uv, valid = project_points(points, k, pose, image_size, cam_mask[None])  # (1, Nr, L, 2), (1, Nr, L)
        rot, trans = pose[0, :, :3, :3], pose[0, :, :3, 3]
        centres = -(rot.transpose(1, 2) @ trans[..., None])[..., 0]  # (Nr, 3) camera centres, grid frame
        distance = torch.cdist(centres, points).masked_fill(~valid[0], float("inf"))  # (Nr, L)
        self.camera = distance.argmin(0)  # (L,) the nearest camera that sees each cell
        self.seen = valid[0].any(0)  # (L,)
        self.coords = to_sample_grid(uv[0], image_size)[:, None]  # (Nr, 1, L, 2)

    def matches(self, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor) -> bool:
        """Whether this is the calibration the renderer was built for."""
        given = (intrinsics, cam_from_grid, cam_mask)
        return all(torch.equal(a, b) for a, b in zip(self.calibration, given, strict=True))

    @torch.no_grad()
    def __call__(self, images: Tensor) -> Tensor:
        """images (Nr, 3, H, W) normalized as ``image_tensor`` makes them -> the tile (Ht, Wt) uint8:
        0 unseen, else 1..255 the grey level."""
        std = torch.from_numpy(STD).to(images)[:, None, None]
        mean = torch.from_numpy(MEAN).to(images)[:, None, None]
        rgb = images.float() * std + mean
        grey = (rgb * GREY.to(images)[:, None, None]).sum(1, keepdim=True)  # (Nr, 1, H, W) 0..255
        sampled = F.grid_sample(grey, self.coords, align_corners=False)[:, 0, 0]  # (Nr, L)
        level = sampled.gather(0, self.camera[None])[0]
        tile = torch.where(self.seen, level.round().clamp(1, 255), torch.zeros_like(level))
        return tile.to(torch.uint8).view(self.grid.shape)


def render_tile(
    images: Tensor, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor, grid: BevGrid
) -> Tensor:
    """One RSU frame's cameras (``rsu_inputs``' tensors: images (Nr, 3, H, W), intrinsics,
    cam_from_grid, cam_mask) -> its tile (Ht, Wt) uint8 over ``grid`` (``TileRenderer``)."""
    return TileRenderer(intrinsics, cam_from_grid, cam_mask, grid, tuple(images.shape[-2:]))(images)


@dataclass(frozen=True)
class TileView:
    """One frame's RSU ground tile as the vehicle holds it: tile (Ht, Wt) uint8 over ``grid``
    (``tile_grid``), grid_from_ego (4, 4) from the frame's pose."""

    tile: Tensor
    grid: BevGrid
    grid_from_ego: Tensor

    @cached_property
    def planes(self) -> tuple[Tensor, Tensor]:
        """The tile as grid_sample reads it, (1, 1, Ht, Wt) each: grey 0..1 and seen 0/1. Made once
        per view: a frame's refiner passes all read the same tile."""
        image = self.tile.float()[None, None]
        return image / 255.0, (image > 0).float()

    def strips(self, ground: Tensor) -> Tensor:
        """(E, P, T, 2) ego-frame ground points -> (E, 2, P, T) (``sample_tile``)."""
        return sample_tile(self.planes, self.grid, self.grid_from_ego, ground.float())


def batch_tiles(batch: dict, grid: BevGrid) -> list[TileView | None]:
    """A collated batch (``collate``) -> each item's tile rendered from its RSU cameras, as its
    RSU renders it (None where the item has no RSU)."""
    out: list[TileView | None] = []
    for i, present in enumerate(batch["rsu_present"].tolist()):
        if not present:
            out.append(None)
            continue
        cams = (batch[k][i] for k in ("rsu_images", "rsu_intrinsics", "rsu_cam_from_grid", "rsu_mask"))
        out.append(TileView(render_tile(*cams, grid), grid, batch["grid_from_ego"][i]))
    return out


def sample_tile(
    planes: tuple[Tensor, Tensor], grid: BevGrid, grid_from_ego: Tensor, strips: Tensor
) -> Tensor:
    """planes (grey, seen) over ``grid`` (``TileView.planes``), grid_from_ego (4, 4), strips
    (E, P, T, 2) ego-frame ground points -> (E, 2, P, T): the grey level there (0..1, zero where
    unseen) and whether an RSU camera sees the point (the tile's cell under it is nonzero)."""
    e, p, t, _ = strips.shape
    flat = strips.reshape(-1, 2)
    rot, trans = grid_from_ego[:2, :2].float(), grid_from_ego[:2, 3].float()
    xy = flat @ rot.T + trans  # (E P T, 2) grid frame
    # BevGrid.to_grid_sample in torch: u runs along the columns (left = y max), v along the rows
    u = (grid.left - xy[:, 1]) / (grid.left + grid.right) * 2 - 1
    v = (grid.front - xy[:, 0]) / (grid.front + grid.rear) * 2 - 1
    coords = torch.stack([u, v], dim=-1)[None, None]
    grey_plane, seen_plane = (plane.to(strips.device) for plane in planes)
    seen = F.grid_sample(seen_plane, coords, mode="nearest", align_corners=False)[0, 0, 0]
    grey = F.grid_sample(grey_plane, coords, mode="bilinear", align_corners=False)[0, 0, 0]
    return torch.stack([grey * seen, seen]).view(2, e, p, t).permute(1, 0, 2, 3).contiguous()
