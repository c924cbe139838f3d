"""How a network is trained: its losses and its schedule, next to the network it trains.

``v2i train`` loads one ``RunConfig`` from a preset, an optional YAML file and the command line
(nested keys: ``network``, ``loss``, ``train``), validated once here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from shared.io import read_yaml_mapping
from shared.model.config import NETWORK_PRESETS, NetworkConfig, Precision, Strict, merge

TrainMode = Literal["v", "vi", "vi-dropout"]


class LossConfig(Strict):
    cls: float = 2.0
    pts: float = 5.0
    dir: float = 0.005
    seg: float = Field(1.0, ge=0, description="auxiliary BEV line segmentation (0: off)")
    seg_pos_weight: float = 4.0
    rsu_relevance: float = Field(
        0.5, ge=0, description="BCE teaching the RSU confidence channel where map elements are (0: off)"
    )
    rsu_lines: float = Field(
        1.0,
        ge=0,
        description="BCE of the RSU line head (network.rsu_line_head) over the RSU grid, with "
        "seg_pos_weight (0: off)",
    )


class TrainConfig(Strict):
    mode: TrainMode = "vi-dropout"
    epochs: int = Field(24, ge=1)
    batch_size: int = Field(
        4, ge=1, description="the global batch: samples per optimizer step, over every process"
    )
    micro_batch: int | None = Field(
        None,
        ge=1,
        description="samples per forward pass on one process; smaller than its share of batch_size, "
        "the gradients of several passes add up (None: the whole share at once)",
    )
    lr: float = Field(2e-4, gt=0, description="the learning rate at the global batch lr_batch")
    lr_batch: int = Field(4, ge=1, description="the global batch that lr is set for")
    lr_scaling: Literal["sqrt", "linear", "none"] = Field(
        "sqrt",
        description="how lr follows batch_size away from lr_batch: x sqrt(batch_size / lr_batch) "
        "(Adam's square-root rule), x batch_size / lr_batch (linear, SGD's) or not at all",
    )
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
    workers: int = Field(0, ge=0, description="data-loading processes per training process")
    precision: Precision = Field(
        "fp32",
        description="bf16: backbone, ground-detail CNN and BEV encoder under bf16 autocast (fast with "
        "AMX/AVX512-BF16 CPUs and recent GPUs); geometry, decoder and losses stay fp32",
    )


class RunConfig(Strict):
    """One training run: the network it trains, its losses and its schedule."""

    network: NetworkConfig = NetworkConfig()
    loss: LossConfig = LossConfig()
    train: TrainConfig = TrainConfig()


# trained from scratch here (no ImageNet weights offline), so the tiny backbone learns at full rate
TRAIN_PRESETS: dict[str, dict] = {
    "tiny": {"epochs": 5, "batch_size": 4, "lr": 5e-4, "backbone_lr_mult": 1.0},
}
PRESETS: tuple[str, ...] = tuple(sorted(NETWORK_PRESETS))


def load_run_config(
    preset: str = "tiny", path: str | Path | None = None, overrides: dict | None = None
) -> RunConfig:
    """A preset, updated by a YAML file (nested keys ``network``, ``loss``, ``train``), then by
    ``overrides`` (the same keys)."""
    if preset not in NETWORK_PRESETS:
        raise ValueError(f"unknown preset '{preset}', expected one of {list(PRESETS)}")
    values = {"network": NETWORK_PRESETS[preset], "train": TRAIN_PRESETS.get(preset, {})}
    if path is not None:
        values = merge(values, read_yaml_mapping(Path(path), "training settings"))
    return RunConfig(**merge(values, overrides or {}))
