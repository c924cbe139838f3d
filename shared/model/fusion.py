"""Vehicle-side fusion: warp the RSU BEV into the ego BEV, then weigh both per cell.

The warp uses the relative pose grid_from_ego (RSU grid frame <- ego frame) and marks the
ego cells the RSU grid does not cover. The uncertainty-aware fusion predicts a confidence
logit per cell for each side and takes the softmax-weighted sum; where the RSU has
nothing (outside its grid, or no RSU message at all) the ego BEV passes through unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from shared.geometry import BevGrid
from shared.model.blocks import conv_bn_relu


class RsuWarp(nn.Module):
    def __init__(self, ego: BevGrid, rsu: BevGrid) -> None:
        super().__init__()
        self.rsu = rsu
        centers = torch.as_tensor(ego.cell_centers(), dtype=torch.float32)  # (He, We, 2)
        self.register_buffer(
            "ego_cells", torch.cat([centers, torch.ones_like(centers[..., :1])], -1), persistent=False
        )
        self.ego_shape = ego.shape

    def coords(self, grid_from_ego: Tensor) -> Tensor:
        """grid_from_ego (B, 4, 4) -> (B, He, We, 2) grid_sample coordinates of each ego cell centre
        in the RSU grid: the batched torch form of ``shared.geometry.bev.warp_grid`` (the tests
        hold the two equal)."""
        planar = grid_from_ego[:, [0, 1]][:, :, [0, 1, 3]]  # (B, 2, 3): x, y rows; x, y, t columns
        xy = torch.einsum("bij,hwj->bhwi", planar, self.ego_cells)  # (B, He, We, 2) in the RSU grid
        g = self.rsu
        u = (g.left - xy[..., 1]) / (g.left + g.right) * 2 - 1  # columns run from left (y max)
        v = (g.front - xy[..., 0]) / (g.front + g.rear) * 2 - 1  # rows run from front (x max)
        return torch.stack([u, v], dim=-1)

    def window(self, grid_from_ego: Tensor, margin: int) -> tuple[slice, slice]:
        """grid_from_ego (B, 4, 4) -> the rows and columns of the RSU cells that any ego cell of
        the batch reads (bilinear, align_corners=False), widened by ``margin`` cells and clipped to
        the grid; the whole grid when none does. What is computed on this window and then warped
        (``forward``'s ``window``) is what the whole grid would give, where ``margin`` covers the
        reach of what was computed."""
        h, w = self.rsu.shape
        coords = self.coords(grid_from_ego)
        col, row = ((coords[..., 0] + 1) * w - 1) / 2, ((coords[..., 1] + 1) * h - 1) / 2
        reads = (col > -1) & (col < w) & (row > -1) & (row < h)
        if not bool(reads.any()):
            return slice(0, h), slice(0, w)

        def span(x: Tensor, size: int) -> slice:
            lo, hi = int(x[reads].min().floor()) - margin, int(x[reads].max().floor()) + 1 + margin
            return slice(max(lo, 0), min(hi + 1, size))

        return span(row, h), span(col, w)

    def forward(
        self, rsu_bev: Tensor, grid_from_ego: Tensor, window: tuple[slice, slice] | None = None
    ) -> tuple[Tensor, Tensor]:
        """rsu_bev (B, C, Hr, Wr), or only the ``window`` (rows, columns) of the RSU grid it covers,
        grid_from_ego (B, 4, 4) -> warped (B, C, He, We), valid (B, 1, He, We)."""
        coords = self.coords(grid_from_ego)
        valid = ((coords.abs() <= 1).all(dim=-1))[:, None].to(rsu_bev.dtype)
        if window is not None:  # the same pixel positions, counted from the window's corner
            (h, w), (rows, cols) = self.rsu.shape, window
            x = ((coords[..., 0] + 1) * w - 1) / 2 - cols.start
            y = ((coords[..., 1] + 1) * h - 1) / 2 - rows.start
            wh = coords.new_tensor([cols.stop - cols.start, rows.stop - rows.start])
            coords = (2 * torch.stack([x, y], dim=-1) + 1) / wh - 1
        warped = F.grid_sample(rsu_bev, coords, mode="bilinear", padding_mode="zeros", align_corners=False)
        return warped, valid


class UncertaintyFusion(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.ego_conf = nn.Conv2d(channels, 1, 3, padding=1)
        self.rsu_conf = nn.Conv2d(channels + 1, 1, 3, padding=1)
        self.refine = conv_bn_relu(channels, channels)

    def forward(
        self, ego: Tensor, rsu: Tensor | None, rsu_conf: Tensor | None, valid: Tensor | None
    ) -> Tensor:
        """ego, rsu (B, C, H, W); rsu_conf (B, 1, H, W) the RSU's own confidence logit;
        valid (B, 1, H, W) 1 where the RSU covers the cell. rsu None: vehicle-only."""
        if rsu is None:
            return self.refine(ego)
        rsu_logit = self.rsu_conf(torch.cat([rsu, rsu_conf], dim=1)).masked_fill(valid < 0.5, float("-inf"))
        # the RSU's share of the per-cell softmax over (ego, RSU) confidences, written as the
        # sigmoid of their difference: the same weights without building the (B, 2, H, W) pair
        rsu_weight = torch.sigmoid(rsu_logit - self.ego_conf(ego))  # (B, 1, H, W), 0 where not covered
        return self.refine(torch.lerp(ego, rsu, rsu_weight))
