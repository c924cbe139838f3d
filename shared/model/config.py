"""The network's typed configuration (architecture only), with the presets tiny / paper-r18 /
paper-r50. Training settings are in shared/training/config.py, the stages after the network in
shared/pipeline/config.py.
"""

from __future__ import annotations

from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, PositiveInt

from shared.geometry.bev import BevGridModel

ImageSize = tuple[PositiveInt, PositiveInt]  # (H, W) pixels
# how the convolution stacks run (V2IHD.set_precision); one list for every config and flag
Precision = Literal["fp32", "bf16"]
PRECISION_NAMES: tuple[str, ...] = get_args(Precision)


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


GridConfig = BevGridModel


class BackboneConfig(Strict):
    name: Literal["resnet18", "resnet50"] = "resnet18"
    channels: int = Field(64, ge=8)
    pretrained: str | None = Field(None, description="local torchvision ResNet .pth; never downloaded")
    stages: tuple[str, ...] = ("layer2", "layer3", "layer4")


class ViewTransformConfig(Strict):
    kind: Literal["gkt", "ipm", "lss"] = "gkt"
    kernel: tuple[int, int] = (3, 3)
    heads: int = 4


class GroundDetailConfig(Strict):
    """The normalized pixels sampled on a grid finer than the BEV, added to each side's BEV
    (shared/model/ground_detail.py); off by default so that older checkpoints load unchanged."""

    width: int = Field(0, ge=0, description="channels of the ground-detail CNN (0: off)")
    oversample: int = Field(2, ge=1, description="fine ground cells per BEV cell along each axis")


class BevEncoderConfig(Strict):
    blocks: int = Field(
        0, ge=0, description="ResNet basic blocks per stage of the BEV encoder after fusion (0: none)"
    )


class DecoderConfig(Strict):
    instances: int = Field(50, ge=1)
    points: int = Field(20, ge=2)
    layers: int = Field(6, ge=1)
    heads: int = 4
    ffn: int = 256
    self_attn: Literal["decoupled", "vanilla"] = "decoupled"
    sampling_points: int = 4
    dropout: float = 0.1


class NetworkConfig(Strict):
    """What the network is (its architecture): what shapes its weights and what it computes.
    How it was trained (shared/training/config.py) and what runs after it (shared/pipeline/) are
    kept apart, so that a reader can hold the network in their head."""

    image_size: ImageSize = Field(
        (1080, 1920),
        description="(H, W) the network sees: the vehicle camera, and the RSU's unless rsu_image_size",
    )
    # an RSU's cameras may run at another input size than the vehicle's (the RSU box has its own
    # compute budget); None: the same as image_size
    rsu_image_size: ImageSize | None = Field(None, description="(H, W) of the RSU cameras")
    backbone: BackboneConfig = BackboneConfig()
    view_transform: ViewTransformConfig = ViewTransformConfig()
    ground_detail: GroundDetailConfig = GroundDetailConfig()
    ego_bev: GridConfig = GridConfig(front=30, rear=30, left=15, right=15, resolution=0.3)
    rsu_bev: GridConfig = GridConfig(front=50, rear=50, left=50, right=50, resolution=0.5)
    max_rsu_cameras: int = 4
    bottleneck_channels: int = Field(16, ge=1, description="channels the RSU sends (C -> C')")
    bev_encoder: BevEncoderConfig = BevEncoderConfig()
    # an auxiliary per-class line head on the decompressed RSU BEV, over the whole RSU grid (training
    # only: the vehicle never runs it)
    rsu_line_head: bool = False
    decoder: DecoderConfig = DecoderConfig()

    @property
    def rsu_input_size(self) -> tuple[int, int]:
        """(H, W) the network sees for the RSU cameras."""
        return self.rsu_image_size or self.image_size


# the paper's network at MapTR's sizes (256 channels, 8 heads, a 512-wide FFN); the paper does
# not give them itself
PAPER_WIDTHS: dict = {"decoder": {"heads": 8, "ffn": 512}, "bev_encoder": {"blocks": 2}}
NETWORK_PRESETS: dict[str, dict] = {
    "paper-r18": {"backbone": {"channels": 256}, **PAPER_WIDTHS},
    "paper-r50": {"backbone": {"name": "resnet50", "channels": 256}, **PAPER_WIDTHS},
    "tiny": {
        "image_size": (144, 256),
        "backbone": {"channels": 64, "stages": ("layer2", "layer3")},
        "view_transform": {"kernel": (3, 1)},
        "ego_bev": {"front": 30, "rear": 30, "left": 15, "right": 15, "resolution": 0.5},
        "rsu_bev": {"front": 45, "rear": 45, "left": 45, "right": 45, "resolution": 1.5},
        "bottleneck_channels": 16,
        "bev_encoder": {"blocks": 2},
        "decoder": {"instances": 30, "points": 10, "layers": 3, "ffn": 128},
    },
}


def merge(base: dict, update: dict) -> dict:
    """``base`` updated by ``update``, nested dicts merged key by key."""
    out = dict(base)
    for key, value in update.items():
        out[key] = (
            merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
        )
    return out


def network_preset(preset: str, overrides: dict | None = None) -> NetworkConfig:
    """A preset's network, updated by ``overrides`` (nested keys)."""
    if preset not in NETWORK_PRESETS:
        raise ValueError(f"unknown network preset '{preset}', expected one of {sorted(NETWORK_PRESETS)}")
    return NetworkConfig(**merge(NETWORK_PRESETS[preset], overrides or {}))
