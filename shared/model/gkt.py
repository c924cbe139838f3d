"""Geometry-guided Kernel Transformer (GKT): the default perspective-view -> BEV transform.

Each BEV cell (on the ground, z = 0) is projected into every camera with its
calibration; only a small kernel window of image features around the projected pixel is
gathered, and the cell's query attends over those N * kh * kw features. Cells no camera
sees get a learned "unseen" value. The projection depends only on the calibration, so a
fixed RSU computes it once.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from shared.geometry import BevGrid
from shared.model.projection import project_points, to_sample_grid


class GKTTransform(nn.Module):
    def __init__(
        self,
        channels: int,
        grid: BevGrid,
        image_size: tuple[int, int],
        feat_stride: int,
        kernel: tuple[int, int] = (3, 3),
        heads: int = 4,
    ) -> None:
        super().__init__()
        self.grid, self.image_size, self.feat_stride, self.heads = grid, image_size, feat_stride, heads
        centers = torch.as_tensor(grid.cell_centers(), dtype=torch.float32).reshape(-1, 2)  # (L, 2)
        self.register_buffer(
            "cells", torch.cat([centers, torch.zeros_like(centers[:, :1])], dim=1), persistent=False
        )
        kh, kw = kernel
        dy, dx = torch.meshgrid(
            torch.arange(kh) - (kh - 1) / 2, torch.arange(kw) - (kw - 1) / 2, indexing="ij"
        )
        # kernel offsets in input-image pixels: one feature cell apart
        offsets = torch.stack([dx, dy], dim=-1).reshape(-1, 2).float() * feat_stride
        self.register_buffer("offsets", offsets, persistent=False)  # (K, 2)
        # the cells' normalized positions, which the query position embedding reads: made once
        # here, so that no forward copies them from host memory (a blocking copy on a GPU)
        normalized = torch.as_tensor(grid.normalize(grid.cell_centers()), dtype=torch.float32)
        self.register_buffer("cells_norm", normalized.reshape(-1, 2), persistent=False)  # (L, 2)
        hb, wb = grid.shape
        self.query = nn.Parameter(torch.randn(channels, hb, wb) * 0.02)
        self.query_pos = nn.Sequential(
            nn.Linear(2, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels)
        )
        self.kernel_pos = nn.Parameter(torch.randn(len(offsets), channels) * 0.02)
        self.to_q = nn.Linear(channels, channels)
        # keys and values are projected on the feature map before sampling: a 1x1 conv commutes
        # with bilinear sampling, and the map is far smaller than cells x cameras x kernel
        self.to_kv = nn.Conv2d(channels, 2 * channels, 1)
        self.out = nn.Linear(channels, channels)
        self.unseen = nn.Parameter(torch.zeros(channels))
        self.norm = nn.LayerNorm(channels)
        self.refine = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
        )

    def gather(
        self, maps: Tensor, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Kernel windows around each cell's projection.

        maps (B, N, C', Hf, Wf) -> (samples (B, N, C', L, K), valid (B, N, L) bool).
        """
        b, n, c = maps.shape[:3]
        # (B, N, L, 2), (B, N, L)
        uv, valid = project_points(self.cells, intrinsics, cam_from_grid, self.image_size, cam_mask)
        uvk = uv[:, :, :, None, :] + self.offsets  # (B, N, L, K, 2)
        grid = to_sample_grid(uvk, self.image_size)
        sampled = F.grid_sample(
            maps.flatten(0, 1), grid.flatten(0, 1), mode="bilinear", padding_mode="zeros", align_corners=False
        )  # (B*N, C', L, K)
        return sampled.unflatten(0, (b, n)), valid

    def forward(self, feats: Tensor, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor) -> Tensor:
        """feats (B, N, C, Hf, Wf), intrinsics (B, N, 3, 3), cam_from_grid (B, N, 4, 4),
        cam_mask (B, N) -> (B, C, Hb, Wb)."""
        b, n, c = feats.shape[:3]
        hb, wb = self.grid.shape
        h, d = self.heads, c // self.heads
        kv_maps = self.to_kv(feats.flatten(0, 1)).unflatten(0, (b, n))  # (B, N, 2C, Hf, Wf)
        kv, valid = self.gather(kv_maps, intrinsics, cam_from_grid, cam_mask)  # (B, N, 2C, L, K), (B, N, L)
        # laid out as (B, N, heads, d, L, K) so the attention below needs no transposed copies
        kv = kv.unflatten(2, (2, h, d))
        keys = kv[:, :, 0] + self.kernel_pos.t().reshape(h, d, 1, -1)  # which kernel tap
        values = kv[:, :, 1]
        query = self.query.flatten(1) + self.query_pos(self.cells_norm.to(feats.dtype)).t()  # (C, L)
        q = self.to_q(query.t()).t().reshape(h, d, -1, 1)  # (h, d, L, 1)
        logits = (keys * q).sum(dim=3) / d**0.5  # (B, N, h, L, K)
        logits = logits.masked_fill(~valid[:, :, None, :, None], float("-inf"))
        norm = torch.logsumexp(logits, dim=(1, 4), keepdim=True)  # over cameras and kernel taps
        weights = torch.exp(logits - norm).nan_to_num(0.0)  # cells nobody sees: all zero
        attended = (values * weights[:, :, :, None]).sum(dim=(1, 5))  # (B, h, d, L)
        attended = self.out(attended.reshape(b, c, -1).transpose(1, 2))  # (B, L, C)
        seen = valid.any(dim=1)[..., None]  # (B, L, 1)
        attended = torch.where(seen, attended, self.unseen)
        bev = self.norm(attended + query.t())  # (B, L, C)
        return self.refine(bev.transpose(1, 2).reshape(b, c, hb, wb))
