"""Lift-Splat-Shoot (Philion & Fidler, ECCV 2020) as a perspective-view -> BEV transform.

Lift: a 1x1 conv predicts, for every feature pixel, a categorical distribution over D depth
bins and a context vector; their outer product is a feature for each of the D frustum
points on the pixel's ray. The frustum points are unprojected with K^-1 and grid_from_cam into
the BEV grid frame. Splat: the features are sum-pooled into the BEV cell each point falls
in (points outside the grid or the height band are dropped). A conv block refines the result.

The depth is the camera z (OpenCV optical axis), as in the paper. For roadside cameras
6-12 m up the height filter acts in the grid frame, i.e. about the ground.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from shared.geometry import BevGrid
from shared.model.blocks import conv_bn_relu
from shared.model.projection import sanitize_cameras


class LSSTransform(nn.Module):
    """Lift-Splat view transform.

    channels: C of the image features (context and output width); grid: the BEV grid;
    image_size: (H, W) the intrinsics refer to; feat_stride: H / Hf; depth_range: (near, far) z-depth
    of the first and last bin centre in metres; depth_bins: D, linearly spaced; z_range: (low,
    high) heights in the grid frame outside which frustum points are dropped.
    """

    def __init__(
        self,
        channels: int,
        grid: BevGrid,
        image_size: tuple[int, int],
        feat_stride: int,
        depth_range: tuple[float, float] = (1.0, 60.0),
        depth_bins: int = 48,
        z_range: tuple[float, float] = (-2.0, 4.0),
    ) -> None:
        super().__init__()
        if depth_bins < 1 or not 0.0 < depth_range[0] <= depth_range[1]:
            raise ValueError(f"bad depth bins {depth_bins} over {depth_range}")
        if z_range[0] >= z_range[1]:
            raise ValueError(f"z_range must be (low, high), got {z_range}")
        self.channels, self.grid = channels, grid
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.feat_stride = int(feat_stride)
        self.depth_bins = int(depth_bins)
        self.z_range = (float(z_range[0]), float(z_range[1]))
        centers = torch.as_tensor(grid.cell_centers(), dtype=torch.float32)  # (Hb, Wb, 2)
        self.register_buffer("cell_centers", centers, persistent=False)
        depths = torch.linspace(float(depth_range[0]), float(depth_range[1]), self.depth_bins)
        self.register_buffer("depth_values", depths, persistent=False)  # (D,)
        self.depth_net = nn.Conv2d(channels, self.depth_bins + channels, 1)
        self.refine = conv_bn_relu(channels)

    def frustum_pixels(self, feat_hw: tuple[int, int], device: torch.device | None = None) -> Tensor:
        """(Hf, Wf, 2) input-image pixel (u, v) of every feature-pixel centre.

        The feature map covers the image extent, so feature pixel (i, j) is centred on
        ((j + 0.5) * W / Wf, (i + 0.5) * H / Hf), the align_corners=False convention.
        """
        hf, wf = feat_hw
        h, w = self.image_size
        v = (torch.arange(hf, dtype=torch.float32, device=device) + 0.5) * (h / hf)
        u = (torch.arange(wf, dtype=torch.float32, device=device) + 0.5) * (w / wf)
        vv, uu = torch.meshgrid(v, u, indexing="ij")
        return torch.stack([uu, vv], dim=-1)

    def frustum_points(self, intrinsics: Tensor, cam_from_grid: Tensor, feat_hw: tuple[int, int]) -> Tensor:
        """Frustum points in the grid frame: (B, N, D, Hf, Wf, 3) metric (x, y, z).

        intrinsics (B, N, 3, 3) for the input image (must be invertible), cam_from_grid (B, N, 4, 4).
        Point (d, i, j) sits at camera z-depth depth_values[d] on the ray of feature pixel (i, j).
        """
        uv = self.frustum_pixels(feat_hw, intrinsics.device)  # (Hf, Wf, 2)
        homog = torch.cat([uv, torch.ones_like(uv[..., :1])], dim=-1)  # (Hf, Wf, 3)
        rays = torch.einsum("bnij,hwj->bnhwi", torch.linalg.inv(intrinsics), homog)  # z = 1 rays
        pts_cam = (
            rays[:, :, None] * self.depth_values.to(rays.dtype)[:, None, None, None]
        )  # (B, N, D, Hf, Wf, 3)
        grid_from_cam = torch.linalg.inv(cam_from_grid)
        rot, trans = grid_from_cam[..., :3, :3], grid_from_cam[..., :3, 3]
        return torch.einsum("bnij,bndhwj->bndhwi", rot, pts_cam) + trans[:, :, None, None, None, :]

    def frustum_cells(
        self, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor, feat_hw: tuple[int, int]
    ) -> tuple[Tensor, Tensor]:
        """Which BEV cell each frustum point falls in.

        intrinsics (B, N, 3, 3), cam_from_grid (B, N, 4, 4), cam_mask (B, N) bool, feat_hw (Hf, Wf).
        Returns (cell (B, N, D, Hf, Wf) long: row * Wb + col in grid.shape, 0 where invalid;
        valid (B, N, D, Hf, Wf) bool: the camera exists, the point lies inside the grid and its
        height inside z_range).
        """
        cam_mask = cam_mask.to(device=intrinsics.device, dtype=torch.bool)
        with torch.autocast(device_type=intrinsics.device.type, enabled=False):  # geometry in fp32
            k, pose = sanitize_cameras(intrinsics.float(), cam_from_grid.float(), cam_mask)
            pts = self.frustum_points(k, pose, feat_hw)
        g = self.grid
        hb, wb = g.shape
        # continuous (row, col) with cell edges at integers; the centres are cell_centers
        row = torch.floor((g.front - pts[..., 0]) / g.resolution)
        col = torch.floor((g.left - pts[..., 1]) / g.resolution)
        z = pts[..., 2]
        valid = (
            (row >= 0)
            & (row < hb)
            & (col >= 0)
            & (col < wb)
            & (z >= self.z_range[0])
            & (z <= self.z_range[1])
            & cam_mask[:, :, None, None, None]
        )
        cell = torch.where(valid, row * wb + col, torch.zeros_like(row)).long()
        return cell, valid

    def lift(self, feats: Tensor) -> tuple[Tensor, Tensor]:
        """feats (B, N, C, Hf, Wf) -> (depth probabilities (B, N, D, Hf, Wf), context (B, N, C, Hf, Wf))."""
        b, n, c, hf, wf = feats.shape
        out = self.depth_net(feats.reshape(b * n, c, hf, wf)).view(b, n, self.depth_bins + c, hf, wf)
        return out[:, :, : self.depth_bins].softmax(dim=2), out[:, :, self.depth_bins :]

    def splat(self, prob: Tensor, context: Tensor, cell: Tensor, valid: Tensor) -> Tensor:
        """Sum-pool the frustum features prob x context into the BEV cells.

        prob (B, N, D, Hf, Wf), context (B, N, C, Hf, Wf), cell / valid (B, N, D, Hf, Wf) from
        frustum_cells. Returns (B, C, Hb, Wb). Only the valid points' outer products are formed.
        """
        b, n, d, hf, wf = prob.shape
        c = context.shape[2]
        hb, wb = self.grid.shape
        ctx = context.permute(0, 1, 3, 4, 2).reshape(b * n * hf * wf, c)  # one row per feature pixel
        pixel = (
            torch.arange(b * n * hf * wf, device=prob.device).view(b, n, 1, hf, wf).expand(b, n, d, hf, wf)
        )
        batch = torch.arange(b, device=prob.device).view(b, 1, 1, 1, 1).expand(b, n, d, hf, wf)
        target = (batch * (hb * wb) + cell)[valid]  # (M,) flattened (batch, cell)
        point_feats = prob[valid][:, None] * ctx[pixel[valid]]  # (M, C)
        bev = torch.zeros(b * hb * wb, c, dtype=point_feats.dtype, device=prob.device)
        bev = bev.index_add(0, target, point_feats)
        return bev.view(b, hb, wb, c).permute(0, 3, 1, 2).contiguous()

    def lift_splat(
        self, feats: Tensor, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor
    ) -> Tensor:
        """The raw splatted BEV before refinement: (B, C, Hb, Wb). Arguments as in forward."""
        prob, context = self.lift(feats)
        cell, valid = self.frustum_cells(intrinsics, cam_from_grid, cam_mask, tuple(feats.shape[-2:]))
        return self.splat(prob, context, cell, valid)

    def forward(self, feats: Tensor, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor) -> Tensor:
        """feats (B, N, C, Hf, Wf): image features of N cameras, Hf = H/feat_stride, Wf = W/feat_stride;
        intrinsics (B, N, 3, 3): K for the input image pixels (H, W) = image_size;
        cam_from_grid (B, N, 4, 4): OpenCV camera from the BEV grid frame (x forward, y left, z up);
        cam_mask (B, N) bool: which cameras exist.
        Returns (B, C, Hb, Wb), (Hb, Wb) = grid.shape, row 0 the front edge, col 0 the left edge."""
        return self.refine(self.lift_splat(feats, intrinsics, cam_from_grid, cam_mask))
