"""Image backbone: torchvision ResNet + FPN, multi-scale features upsampled to one stride and stacked."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import torch
import torch.nn.functional as F
import torchvision
from torch import Tensor, nn
from torchvision.models.feature_extraction import create_feature_extractor
from torchvision.ops import FeaturePyramidNetwork

STRIDES = {"layer1": 4, "layer2": 8, "layer3": 16, "layer4": 32}  # torchvision ResNet stage -> stride
STAGE_CHANNELS = {
    "resnet18": {"layer1": 64, "layer2": 128, "layer3": 256, "layer4": 512},
    "resnet50": {"layer1": 256, "layer2": 512, "layer3": 1024, "layer4": 2048},
}


def feature_stride(stages: tuple[str, ...]) -> int:
    """Stride of the backbone's output: that of its finest stage (8 from layer2, 4 from layer1)."""
    return STRIDES[stages[0]]


def load_pretrained(model: nn.Module, path: str | None) -> None:
    """Load ImageNet weights from a local file only (no download at run time)."""
    if path is None:
        return
    file = Path(path)
    if not file.is_file():
        raise FileNotFoundError(
            f"backbone.pretrained: weights file '{file}' does not exist (a local .pth is expected)"
        )
    state = torch.load(file, map_location="cpu", weights_only=True)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if len(missing) > 10:
        raise ValueError(
            f"backbone.pretrained: '{file}' does not look like torchvision ResNet weights "
            f"({len(missing)} keys missing, e.g. {missing[:3]})"
        )


class Backbone(nn.Module):
    """(B, 3, H, W) normalized images -> (B, C, H/s, W/s) features, s = feature_stride(stages).

    The chosen ResNet stages (default 2-4) go through an FPN; each level is upsampled to the
    finest one's stride (8 from layer2; 4 when layer1 is included, for small images) and the
    levels are concatenated and mixed by a 1x1 conv (the paper: "upsample the pyramid features
    to a uniform size and stack them"). Stages not asked for are not built into the graph (the
    tiny preset drops layer4, 75% of ResNet-18's weights).
    """

    def __init__(
        self,
        name: str = "resnet18",
        channels: int = 64,
        pretrained: str | None = None,
        stages: tuple[str, ...] = ("layer2", "layer3", "layer4"),
    ) -> None:
        super().__init__()
        if name not in STAGE_CHANNELS:
            raise ValueError(
                f"backbone.name: '{name}' is not supported, expected one of {sorted(STAGE_CHANNELS)}"
            )
        resnet = getattr(torchvision.models, name)(weights=None)
        load_pretrained(resnet, pretrained)
        order = list(STRIDES)
        if (
            not stages
            or any(s not in STRIDES for s in stages)
            or list(stages) != order[order.index(stages[0]) :][: len(stages)]
        ):
            raise ValueError(f"backbone.stages: {stages} must be consecutive stages of {order}")
        if stages[0] not in ("layer1", "layer2"):
            raise ValueError(f"backbone.stages: {stages} must start with layer1 or layer2")
        self.stages = stages
        self.stride = feature_stride(stages)
        self.body = create_feature_extractor(resnet, {k: k for k in stages})
        self.fpn = FeaturePyramidNetwork([STAGE_CHANNELS[name][k] for k in stages], channels)
        self.mix = nn.Sequential(
            nn.Conv2d(channels * len(stages), channels, 1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(True),
        )

    def forward(self, images: Tensor) -> Tensor:
        """(B, 3, H, W) -> (B, C, H/s, W/s)."""
        levels = self.fpn(OrderedDict(self.body(images)))
        size = levels[self.stages[0]].shape[-2:]
        stacked = [
            F.interpolate(levels[k], size=size, mode="bilinear", align_corners=False) for k in self.stages
        ]
        return self.mix(torch.cat(stacked, dim=1))
