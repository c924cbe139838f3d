"""Typed model and training configuration, with the presets tiny / paper-r18 / paper-r50.

Loaded once from a preset plus an optional YAML file of overrides (nested keys), then
passed around as plain pydantic objects.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, PositiveInt, model_validator

from shared.geometry.bev import BevGridModel
from shared.io import read_yaml_mapping
from shared.map_elements import MapClass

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
    seg_rescore: float = Field(
        0.5,
        ge=0,
        description="scores times the BEV line head's mean probability of their class along the "
        "element, to this power (shared.model.predict; 0: the class probability alone)",
    )


class RescorerConfig(Strict):
    """Learned pair scores (shared/model/rescorer.py), fitted after training by ``v2i rescore``;
    off in every preset, so that a network scores by decoder.seg_rescore until one is fitted."""

    hidden: int = Field(0, ge=0, description="width of the rescorer's two hidden layers (0: none)")
    network_features: bool = Field(
        False,
        description="also read the last decoder layer's instance feature and the fused BEV along "
        "each element (3 x backbone.channels features more; v2i rescore turns it on)",
    )


class RefinerConfig(Strict):
    """Ground-strip refinement of the decoded elements from the front image
    (shared/model/refiner.py), fitted after training by ``v2i refine``; off in every preset."""

    width: int = Field(0, ge=0, description="channels of the refiner's CNN (0: none)")
    points: int = Field(20, ge=2, description="points along each element that the refiner moves")
    reach_m: float = Field(1.6, gt=0, description="how far along the normal each strip looks, each way")
    step_m: float = Field(0.1, gt=0, description="ground spacing of the strip's samples")
    # a frame holds about 8 GT elements; the elements ranked below its best 10 are near-duplicates
    # and false positives, whose placement moved the mAP by 0.06 or less on three val sets, and the
    # refiner's cost grows with the elements it moves (docs/RESULTS.md, stage 18)
    top_k: int = Field(10, ge=0, description="refine a frame's best this many elements (0: all of them)")
    rsu_tile_m: float = Field(
        0.0, ge=0, description="cells of the RSU ground tile the refiner also reads (0: the front image only)"
    )
    passes: int = Field(
        1, ge=1, description="times the refiner reads the strips again around where it last put each element"
    )
    fill_unsure: list[MapClass] = Field(
        default_factory=list,
        description="classes whose points the refiner is not sure of follow the sure points next to them",
    )


class CrossingsConfig(Strict):
    """Rectangle refinement of the decoded pedestrian crossings from the front image and the RSU's
    ground tile (shared/model/crossing_refiner.py), fitted after training by ``v2i refine-crossings``;
    off in every preset. It reads the tile the strip refiner reads (``refiner.rsu_tile_m``)."""

    width: int = Field(0, ge=0, description="channels of the crossing refiner's CNN (0: none)")
    points: int = Field(16, ge=2, description="points along each edge where the images are read")
    reach_m: float = Field(3.0, gt=0, description="how far each edge may move, each way")
    step_m: float = Field(0.1, gt=0, description="ground spacing of the strip's samples")
    passes: int = Field(
        1, ge=1, description="times the refiner reads the edges again around where it last put each rectangle"
    )


class PlacementScorerConfig(Strict):
    """Scores after placement (shared/model/placement_scorer.py): a per-class logistic model over
    each element's score and how sure its refiners were, fitted after them by ``v2i
    rescore-placed``; off in every preset."""

    fitted: bool = Field(False, description="the network has a fitted placement scorer")


class OneToManyConfig(Strict):
    """Hybrid matching (H-DETR; MapTRv2's one-to-many): a training-only group of ``instances``
    extra queries, matched one-to-one against every GT repeated ``repeats`` times, its losses
    times ``weight`` added; each GT then teaches several queries per step instead of one."""

    instances: int = Field(0, ge=0, description="extra training-only instance queries (0: off)")
    repeats: int = Field(3, ge=1, description="copies of each GT element the extra group is matched to")
    weight: float = Field(1.0, ge=0)


class LossConfig(Strict):
    cls: float = 2.0
    pts: float = 5.0
    dir: float = 0.005
    seg: float = Field(1.0, ge=0, description="auxiliary BEV line segmentation (0: off)")
    seg_pos_weight: float = 4.0
    quality_m: float = Field(
        0.0,
        ge=0,
        description="a matched query's class target is exp(-d / quality_m), d its mean point "
        "distance (m) to its GT; 0: one-hot targets",
    )
    rsu_relevance: float = Field(
        0.5, ge=0, description="BCE teaching the RSU confidence channel where map elements are (0: off)"
    )
    one_to_many: OneToManyConfig = OneToManyConfig()
    rsu_lines: float = Field(
        1.0,
        ge=0,
        description="BCE of the RSU line head (model.rsu_line_head) over the RSU grid, with "
        "seg_pos_weight (0: off)",
    )


class TrainConfig(Strict):
    mode: Literal["v", "vi", "vi-dropout"] = "vi-dropout"
    epochs: int = Field(24, ge=1)
    batch_size: int = Field(4, ge=1)
    lr: float = 2e-4
    backbone_lr_mult: float = 0.1
    weight_decay: float = 1e-4
    milestones: tuple[float, float] = (0.7, 0.9)
    gamma: float = 1.0 / 3.0
    warmup_steps: int = Field(100, ge=0, description="linear warm-up from lr/1000")
    grad_clip: float = 35.0
    rsu_drop_prob: float = Field(0.2, ge=0, le=1, description="vi-dropout: train as if the link failed")
    rsu_delay_prob: float = Field(0.2, ge=0, le=1, description="vi-dropout: use the previous RSU frame")
    rsu_sparse_prob: float = Field(
        0.2, ge=0, le=1, description="vi-dropout: the message arrives sparsified, as the codec sends it"
    )
    rsu_sparse_threshold: float = Field(0.5, gt=0, lt=1, description="confidence the sparsified cells pass")
    seed: int = 0
    workers: int = 0
    precision: Precision = Field(
        "fp32",
        description="bf16: backbone, ground-detail CNN and BEV encoder under bf16 autocast (fast with "
        "AMX/AVX512-BF16 CPUs and recent GPUs); geometry, decoder and losses stay fp32",
    )


class ModelConfig(Strict):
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
    # default off so that checkpoints made before it existed load unchanged; every preset turns it on
    bev_encoder: BevEncoderConfig = BevEncoderConfig()
    # an auxiliary per-class line head on the decompressed RSU BEV, over the whole RSU grid (training
    # only: the vehicle never runs it); off by default so that older checkpoints load unchanged
    rsu_line_head: bool = False
    decoder: DecoderConfig = DecoderConfig()
    rescorer: RescorerConfig = RescorerConfig()
    refiner: RefinerConfig = RefinerConfig()
    crossings: CrossingsConfig = CrossingsConfig()
    placement_scorer: PlacementScorerConfig = PlacementScorerConfig()
    loss: LossConfig = LossConfig()
    train: TrainConfig = TrainConfig()

    @model_validator(mode="after")
    def _rescore_needs_the_line_head_trained(self) -> ModelConfig:
        if self.decoder.seg_rescore > 0 and self.loss.seg == 0:
            raise ValueError(
                "decoder.seg_rescore > 0 reads the BEV line head, which loss.seg = 0 leaves untrained: "
                "set decoder.seg_rescore to 0 or loss.seg above 0"
            )
        if self.rescorer.hidden > 0 and self.loss.seg == 0:
            raise ValueError(
                "rescorer.hidden > 0 reads the BEV line head, which loss.seg = 0 leaves untrained"
            )
        return self

    @property
    def rsu_input_size(self) -> tuple[int, int]:
        """(H, W) the network sees for the RSU cameras."""
        return self.rsu_image_size or self.image_size


# the paper's network at MapTR's sizes (256 channels, 8 heads, a 512-wide FFN); the paper does
# not give them itself
PAPER_WIDTHS: dict = {"decoder": {"heads": 8, "ffn": 512}, "bev_encoder": {"blocks": 2}}
PRESETS: dict[str, dict] = {
    "paper-r18": {"backbone": {"channels": 256}, **PAPER_WIDTHS},
    "paper-r50": {
        "backbone": {"name": "resnet50", "channels": 256},
        "image_size": (1080, 1920),
        **PAPER_WIDTHS,
    },
    "tiny": {
        "image_size": (144, 256),
        "backbone": {"channels": 64, "stages": ("layer2", "layer3")},
        "view_transform": {"kernel": (3, 1)},
        "ego_bev": {"front": 30, "rear": 30, "left": 15, "right": 15, "resolution": 0.5},
        "rsu_bev": {"front": 45, "rear": 45, "left": 45, "right": 45, "resolution": 1.5},
        "bottleneck_channels": 16,
        "bev_encoder": {"blocks": 2},
        "decoder": {"instances": 30, "points": 10, "layers": 3, "ffn": 128},
        # trained from scratch here (no ImageNet weights offline), so the backbone learns at full rate
        "train": {"epochs": 5, "batch_size": 4, "lr": 5e-4, "backbone_lr_mult": 1.0},
    },
}


def merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for key, value in update.items():
        out[key] = (
            merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
        )
    return out


def load_model_config(
    preset: str = "tiny", path: str | Path | None = None, overrides: dict | None = None
) -> ModelConfig:
    """A preset, updated by a YAML file (nested keys), then by ``overrides``."""
    if preset not in PRESETS:
        raise ValueError(f"unknown model preset '{preset}', expected one of {sorted(PRESETS)}")
    values = dict(PRESETS[preset])
    if path is not None:
        values = merge(values, read_yaml_mapping(Path(path), "model settings"))
    return ModelConfig(**merge(values, overrides or {}))
