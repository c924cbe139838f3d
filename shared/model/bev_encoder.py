"""BEV encoder: context for every cell of the fused BEV before the map decoder reads it.

The view transform fills each BEV cell from the pixels it projects to, cell by cell; a lane
divider is a long thin structure and a crossing a striped block several metres across, so
the decoder's few sampling points need features that have already seen the neighbourhood.
The paper runs two transformer encoder layers here; on a CPU a small two-level U-Net of
torchvision ResNet basic blocks gives the same wide context far cheaper:

    x (B, C, H, W) -> stage 1 (B, C, H/2, W/2) -> stage 2 (B, C, H/4, W/4)
    -> upsample, add stage 1 -> upsample, add x -> 3x3 conv -> (B, C, H, W)

With 2 basic blocks per stage a cell's output has seen about 50 x 50 input cells (25 m
across at the tiny preset's 0.5 m cells).
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.models.resnet import BasicBlock

from shared.model.blocks import conv_bn_relu


def _stage(channels: int, blocks: int) -> nn.Sequential:
    """Halve the resolution with a strided basic block, then ``blocks - 1`` more at that size."""
    down = nn.Sequential(nn.Conv2d(channels, channels, 1, stride=2, bias=False), nn.BatchNorm2d(channels))
    layers = [BasicBlock(channels, channels, stride=2, downsample=down)]
    layers += [BasicBlock(channels, channels) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class BevEncoder(nn.Module):
    """(B, C, H, W) -> (B, C, H, W); any H, W (odd sizes are upsampled back exactly)."""

    def __init__(self, channels: int, blocks: int = 2) -> None:
        super().__init__()
        if blocks < 1:
            raise ValueError(f"bev_encoder.blocks: {blocks}, expected >= 1 (0 means no encoder at all)")
        self.to_half = _stage(channels, blocks)
        self.to_quarter = _stage(channels, blocks)
        self.out = conv_bn_relu(channels)

    def forward(self, x: Tensor) -> Tensor:
        half = self.to_half(x)  # (B, C, H/2, W/2)
        quarter = self.to_quarter(half)  # (B, C, H/4, W/4)
        half = half + F.interpolate(quarter, size=half.shape[-2:], mode="bilinear", align_corners=False)
        return self.out(x + F.interpolate(half, size=x.shape[-2:], mode="bilinear", align_corners=False))
