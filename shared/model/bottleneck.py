"""The RSU feature bottleneck: what crosses the radio link is C' channels, not C.

The compressor runs on the RSU, the decompressor on the vehicle; both train end to end
with the rest of the network. The RSU also sends a per-cell confidence logit, which the
vehicle's fusion uses and the codec can use to send only confident cells.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from shared.model.blocks import conv_bn_relu


class Compressor(nn.Module):
    """(B, C, H, W) RSU BEV -> (B, C' + 1, H, W): C' feature channels, then 1 confidence logit."""

    def __init__(self, channels: int, bottleneck: int) -> None:
        super().__init__()
        self.body = conv_bn_relu(channels, channels)
        self.squeeze = nn.Conv2d(channels, bottleneck, 1)
        self.confidence = nn.Conv2d(channels, 1, 1)

    def forward(self, bev: Tensor) -> Tensor:
        x = self.body(bev)
        return torch.cat([self.squeeze(x), self.confidence(x)], dim=1)


class Decompressor(nn.Module):
    """(B, C', H, W) received features -> (B, C, H, W)."""

    def __init__(self, bottleneck: int, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            conv_bn_relu(bottleneck, channels), nn.Conv2d(channels, channels, 3, padding=1)
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.body(x)
