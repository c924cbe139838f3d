"""What every replaying process (RSU or vehicle) is told and loads: its drive, model and router."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.checkpoint import Checkpoint, load_pipeline
from shared.data.loader import V2IDataset
from shared.data.replay import default_sequence, sequence_samples
from shared.data.sample import Sample
from shared.model.config import Precision
from shared.pipeline.config import Profile
from shared.pipeline.pipeline import MapPipeline
from shared.transport.keys import chunk_field

# Zenoh callbacks and the loop's link timer share the GIL with the inference thread, whose
# Python glue between torch ops would otherwise hold it for up to 5 ms (the default interval)
# while a received frame waits to be stamped and handed over.
GIL_SWITCH_INTERVAL_S = 0.0005


class NodeConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    data: Path = Field(description="dataset folder to replay")
    checkpoint: Path
    sequence: str | None = Field(None, description="drive to replay (default: the first val drive)")
    split: str | None = None
    region: Annotated[str, chunk_field("region")] = "demo"
    zenoh_config: Path | None = Field(
        None,
        description="json5 session config; default deploy/zenoh/rsu.json5 or vehicle.json5: a client "
        "of the router, so a node without one fails at start instead of running alone",
    )
    connect: list[str] | None = Field(None, description="router endpoints, overriding the config's")
    speed: float = Field(1.0, ge=0, description="1 = recorded rate, 0 = as fast as possible")
    start_wall_us: int | None = Field(None, description="shared replay start; default: now")
    threads: int = Field(1, ge=1, description="torch threads")
    precision: Precision = Field(
        "fp32",
        description="bf16: backbone, ground-detail CNN and BEV encoder under bf16 autocast "
        "(CPUs with AMX, GPUs)",
    )
    profile: Profile = Field(
        "default", description="the stages after the network (a vehicle's; the RSU runs the network only)"
    )
    runtime: Literal["torch", "onnx"] = Field(
        "torch", description="onnx: the network and the fitted heads on onnxruntime, from --onnx"
    )
    onnx: Path | None = Field(None, description="the checkpoint's export folder (v2i export CKPT --out DIR)")

    @model_validator(mode="after")
    def _onnx_needs_its_export(self) -> NodeConfig:
        if self.runtime == "onnx" and self.onnx is None:
            raise ValueError(
                f"runtime onnx runs an export folder, which onnx (--onnx DIR) names: "
                f"v2i export {self.checkpoint} --out DIR makes one"
            )
        return self


def load_node(cfg: NodeConfig) -> tuple[V2IDataset, str, list[Sample], MapPipeline, Checkpoint]:
    """(dataset, sequence, its samples in capture order, the checkpoint's pipeline with its
    network in eval mode, the checkpoint)."""
    torch.set_num_threads(cfg.threads)
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    ds = V2IDataset(cfg.data, split=cfg.split)
    sequence = cfg.sequence or default_sequence(ds)
    pipeline, ckpt = load_pipeline(cfg.checkpoint, cfg.profile, precision=cfg.precision)
    if cfg.runtime == "onnx":
        from shared.export.onnx_runtime import onnx_pipeline  # onnxruntime only where asked for

        pipeline = onnx_pipeline(pipeline, cfg.onnx, cfg.checkpoint, cfg.threads)
    return ds, sequence, sequence_samples(ds, sequence), pipeline, ckpt
