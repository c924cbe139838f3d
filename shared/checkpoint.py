"""Checkpoint files: written atomically, read with a one-line error, and loaded into a pipeline.

A checkpoint holds, in sections that can change alone:
- ``network``: the architecture (``NetworkConfig``) and its weights;
- ``training``: how those weights were trained (``loss`` and ``train``, shared/training/config.py),
  kept as a record: the runtime reads only whether the RSU half was trained;
- ``pipeline``: the heads fitted after training (``HeadsConfig`` and their weights) and the
  profiles that run them (``PipelineConfig`` by name: ``default``, and ``full`` where fitted);
- ``meta``: how the file was made (commands, lineage, loss history).
Training checkpoints (``last.pt``) also hold the optimizer, scheduler and position for ``--resume``.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import torch
from pydantic import ValidationError

from shared.io import as_created, validation_message
from shared.model.config import NetworkConfig, Precision
from shared.model.v2i_hd import V2IHD, build_network
from shared.pipeline.config import PROFILE_NAMES, HeadsConfig, PipelineConfig, network_only
from shared.pipeline.pipeline import Heads, MapPipeline

FORMAT = "v2i-hd-checkpoint"
VERSION = 2


class CheckpointError(Exception):
    """A checkpoint file is missing, not one of ours, or not fit for its use; the message names the file."""


@dataclass
class Checkpoint:
    """A checkpoint's sections (module docstring); ``path`` is where it was read from, for errors."""

    network: NetworkConfig
    weights: dict[str, torch.Tensor]
    training: dict
    heads: HeadsConfig = field(default_factory=HeadsConfig)
    head_weights: dict[str, torch.Tensor] = field(default_factory=dict)
    profiles: dict[str, PipelineConfig] = field(default_factory=dict)
    meta: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def line_head_trained(self) -> bool:
        """Whether the BEV line head (``bev_seg``, what line-evidence scores read) was trained."""
        return float(self.training.get("loss", {}).get("seg", 1.0)) > 0

    @property
    def trained_mode(self) -> str:
        """``train.mode`` of the run that made the network: v, vi or vi-dropout."""
        return str(self.training.get("train", {}).get("mode", "vi-dropout"))

    def profile(self, name: str = "default") -> PipelineConfig:
        """The named profile; a file without profiles (a network, or one fitted part of the way)
        runs its own top pairs, scored by its rescorer if it has one, else by the line evidence
        where its line head was trained."""
        if name in self.profiles:
            return self.profiles[name]
        if not self.profiles and name in PROFILE_NAMES:
            if self.heads.rescorer is not None:
                return network_only("rescorer")
            return network_only("line_evidence" if self.line_head_trained else "class")
        known = ", ".join(sorted(self.profiles)) or "none"
        raise CheckpointError(f"{self.path}: has no profile '{name}' (it has: {known})")

    def payload(self) -> dict:
        """The dict ``write_checkpoint`` saves."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "network": {"config": self.network.model_dump(mode="json"), "weights": self.weights},
            "training": self.training,
            "pipeline": {
                "heads": self.heads.model_dump(mode="json"),
                "weights": self.head_weights,
                "profiles": {k: v.model_dump(mode="json") for k, v in self.profiles.items()},
            },
            "meta": self.meta,
        }


def save_atomic(payload: dict, path: Path) -> None:
    """torch.save via a temporary file + rename: a run killed mid-write keeps the old file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        as_created(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_checkpoint(ckpt: Checkpoint, path: Path, **extra: object) -> None:
    """Save ``ckpt`` (plus ``extra`` top-level entries, e.g. a run's optimizer) atomically."""
    save_atomic({**ckpt.payload(), **extra}, path)


def read_payload(path: str | Path) -> dict:
    """The raw dict of one of our checkpoint files, of this version."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file is missing")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a V2I-HD checkpoint (expected format '{FORMAT}')")
    if payload.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format version {payload.get('version')}, this code reads version "
            f"{VERSION} (rebuild it with `make checkpoints`, or use the code of its own time)"
        )
    return payload


def read_checkpoint(path: str | Path) -> Checkpoint:
    """A checkpoint file's sections, validated; a one-line CheckpointError naming the file."""
    return checkpoint_of(path, read_payload(path))


def checkpoint_of(path: str | Path, payload: dict) -> Checkpoint:
    """``read_checkpoint`` of a payload already read from ``path``."""
    try:
        network, pipeline = payload["network"], payload["pipeline"]
        ckpt = Checkpoint(
            network=NetworkConfig(**network["config"]),
            weights=network["weights"],
            training=dict(payload.get("training", {})),
            heads=HeadsConfig(**pipeline["heads"]),
            head_weights=pipeline["weights"],
            profiles={k: PipelineConfig(**v) for k, v in pipeline["profiles"].items()},
            meta=payload.get("meta", {}),
            path=Path(path),
        )
    except ValidationError as exc:
        raise CheckpointError(validation_message(exc, f"{path}: checkpoint config")) from None
    except (TypeError, KeyError, AttributeError) as exc:
        raise CheckpointError(
            f"{path}: checkpoint sections are not readable ({type(exc).__name__}: {exc})"
        ) from None
    return ckpt


def load_state(module: torch.nn.Module, state: dict, path: Path | None, what: str) -> None:
    """``module.load_state_dict(state)``, a CheckpointError naming the first misfit tensor otherwise."""
    try:
        module.load_state_dict(state)
    except RuntimeError as exc:  # torch lists every misfit tensor; name the first
        lines = str(exc).strip().splitlines()
        detail = next((line.strip() for line in lines[1:] if line.strip()), lines[0] if lines else "")
        raise CheckpointError(f"{path}: {what} weights do not fit their own config ({detail})") from None


def load_network(ckpt: Checkpoint, device: str | torch.device = "cpu") -> V2IHD:
    """The checkpoint's network in eval mode, rebuilt from its own config."""
    # never reach for pretrained backbone files at load time: the weights are in the checkpoint
    cfg = ckpt.network.model_copy(
        update={"backbone": ckpt.network.backbone.model_copy(update={"pretrained": None})}
    )
    network = build_network(cfg)
    load_state(network, ckpt.weights, ckpt.path, "network")
    return network.to(device).eval()


def load_heads(ckpt: Checkpoint, device: str | torch.device = "cpu") -> Heads:
    """The checkpoint's fitted heads (each None where it was not fitted) in eval mode."""
    heads = Heads(ckpt.heads, ckpt.network)
    load_state(heads, ckpt.head_weights, ckpt.path, "pipeline")
    return heads.to(device).eval()


def load_pipeline(
    path: str | Path,
    profile: str | PipelineConfig = "default",
    device: str | torch.device = "cpu",
    precision: Precision = "fp32",
) -> tuple[MapPipeline, Checkpoint]:
    """A checkpoint's network and heads as a profile runs them (one of the checkpoint's, by name,
    or one given whole); and the checkpoint."""
    ckpt = read_checkpoint(path)
    network = load_network(ckpt, device)
    network.set_precision(precision)
    cfg = ckpt.profile(profile) if isinstance(profile, str) else profile
    if cfg.scores == "line_evidence" and not ckpt.line_head_trained:
        raise CheckpointError(
            f"{path}: scores line_evidence read the BEV line head, which this network never trained "
            "(loss.seg 0)"
        )
    try:
        pipeline = MapPipeline(network, load_heads(ckpt, device), cfg)
    except ValueError as exc:
        raise CheckpointError(f"{path}: {exc}") from None
    return pipeline, ckpt


# the modules whose weights make an RSU message what it is (V2IHD.encode_rsu)
RSU_HALF = ("backbone.", "rsu_view.", "rsu_detail.", "compressor.")


def rsu_half_id(ckpt: Checkpoint) -> str:
    """What an RSU's meta names as its ``model_id`` and a vehicle requires of it: a digest of the
    RSU half's config and weights, so that a vehicle fuses only messages its fusion was trained
    on. Two files of one training run (e.g. with different fitted heads) share it."""
    digest = hashlib.sha256()
    for part in ("rsu_bev", "rsu_input_size", "bottleneck_channels"):
        digest.update(repr(getattr(ckpt.network, part)).encode())
    for name in sorted(k for k in ckpt.weights if k.startswith(RSU_HALF)):
        tensor = ckpt.weights[name].detach().cpu().contiguous()
        digest.update(name.encode() + str(tuple(tensor.shape)).encode() + str(tensor.dtype).encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return "sha256:" + digest.hexdigest()[:32]


def require_rsu_half(ckpt: Checkpoint, use: str) -> None:
    """CheckpointError when a network trained vehicle-only (train.mode v) is asked to ``use`` its
    RSU half, which never learned anything: its numbers would look like results and mean nothing."""
    if ckpt.trained_mode == "v":
        raise CheckpointError(
            f"{ckpt.path}: trained vehicle-only (train.mode v), so its RSU half is untrained: "
            f"it cannot {use} (a vehicle-only run: --mode v / --no-rsu)"
        )
