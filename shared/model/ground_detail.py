"""Ground detail: the input pixels themselves, mapped onto a finer copy of the BEV grid.

Map elements are paint on the ground, where inverse perspective mapping is exact. The
backbone's stride-8 features give one sample per 0.8-2.6 m across a marking at the tiny input
(``bench_resolution``), so a stripe's place inside a BEV cell is lost before any view transform
sees it. Here the normalized image is sampled on a grid ``oversample`` times finer than the BEV
(with a channel saying which fine cells a camera sees), and a small CNN brings that down to the
BEV's cells. Its output is added to the view transform's BEV; the last 1x1 convolution starts at
zero, so a network grown with it (``--init``) starts out computing what it computed before.

Data path: images (B, N, 3, H, W) -> ground samples (B, 4, o*Hb, o*Wb) -> CNN -> (B, C, Hb, Wb).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor, nn

from shared.geometry import BevGrid
from shared.model.blocks import conv_bn_relu
from shared.model.projection import lift_to_heights, sample_cameras


class GroundDetail(nn.Module):
    """channels: C of the BEV it adds to; grid: that BEV's grid; image_size: (H, W) of the input
    images the intrinsics refer to; width: channels of the CNN; oversample: fine cells per BEV
    cell along each axis."""

    def __init__(
        self, channels: int, grid: BevGrid, image_size: tuple[int, int], width: int, oversample: int
    ) -> None:
        super().__init__()
        if oversample < 1:
            raise ValueError(f"GroundDetail oversample must be >= 1, got {oversample}")
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.fine = dataclasses.replace(grid, resolution=grid.resolution / oversample)
        hb, wb = grid.shape
        if self.fine.shape != (hb * oversample, wb * oversample):
            raise ValueError(f"GroundDetail: grid {grid.shape} does not split into {oversample}x finer cells")
        xy = torch.as_tensor(self.fine.cell_centers(), dtype=torch.float32).reshape(-1, 2)
        self.register_buffer("points", lift_to_heights(xy), persistent=False)  # (P, 3) on the ground
        self.cnn = nn.Sequential(
            conv_bn_relu(4, width),  # RGB + seen, on the fine grid
            nn.Conv2d(width, width, oversample, stride=oversample, bias=False),  # fine -> BEV cells
            nn.BatchNorm2d(width),
            nn.ReLU(True),
            conv_bn_relu(width),
        )
        self.out = nn.Conv2d(width, channels, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def sample(self, images: Tensor, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor) -> Tensor:
        """(B, 4, o*Hb, o*Wb): the cameras' mean normalized RGB on each fine ground cell (zero where
        none sees it) and a 0/1 channel saying whether one does. Arguments as in forward."""
        b = images.shape[0]
        h, w = self.fine.shape
        total, count = sample_cameras(
            images, self.points, intrinsics, cam_from_grid, cam_mask, self.image_size
        )
        seen = (count > 0).to(total.dtype)[:, None]  # (B, 1, P)
        rgb = total / count.clamp(min=1).to(total.dtype)[:, None]
        return torch.cat([rgb, seen], dim=1).view(b, 4, h, w)

    def forward(self, images: Tensor, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor) -> Tensor:
        """images (B, N, 3, H, W) normalized, (H, W) = image_size; intrinsics (B, N, 3, 3);
        cam_from_grid (B, N, 4, 4): OpenCV camera from the grid frame; cam_mask (B, N) bool.
        Returns (B, C, Hb, Wb), to be added to the view transform's BEV on the same grid."""
        # the pixels' sampling stays fp32 on every device (autocast's op lists differ between CPU
        # and CUDA): bf16 would round the colours, and so a faint stripe's contrast, to 8 bits
        with torch.autocast(device_type=images.device.type, enabled=False):
            fine = self.sample(images.float(), intrinsics, cam_from_grid, cam_mask)
        return self.out(self.cnn(fine))
