"""Checkpoints: written atomically, loaded with a clear error, carrying their own config.

A checkpoint holds the model config, so ``load_model(path)`` rebuilds the exact network.
Training checkpoints also hold the optimizer, scheduler and position for ``--resume``;
shipped ones (``export``) hold weights and metadata only.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch
from pydantic import ValidationError

from shared.io import as_created, validation_message
from shared.model.config import ModelConfig
from shared.model.v2i_hd import V2IHD, build_model

FORMAT = "v2i-hd-checkpoint"


class CheckpointError(Exception):
    """A checkpoint file is missing or not one of ours; the message names the file."""


def save_atomic(payload: dict, path: Path) -> None:
    """torch.save via a temporary file + rename: a run killed mid-write keeps the old checkpoint."""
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


def read(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file is missing")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a V2I-HD checkpoint (expected format '{FORMAT}')")
    return payload


def config_of(path: str | Path, payload: dict) -> ModelConfig:
    """The network config a checkpoint was written with; a one-line CheckpointError if this
    code cannot read it (a newer or hand-edited file)."""
    try:
        return ModelConfig(**payload["config"])
    except ValidationError as exc:
        raise CheckpointError(validation_message(exc, f"{path}: checkpoint config")) from None
    except (TypeError, KeyError) as exc:
        raise CheckpointError(f"{path}: checkpoint has no readable config ({type(exc).__name__})") from None


def load_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[V2IHD, dict]:
    """Rebuild the network from a checkpoint's own config; returns (model in eval mode, metadata)."""
    return model_from(path, read(path), device)


def model_from(path: str | Path, payload: dict, device: str | torch.device = "cpu") -> tuple[V2IHD, dict]:
    """``load_model`` of a payload already read from ``path`` (named in errors)."""
    cfg = config_of(path, payload)
    # never reach for pretrained backbone files at load time: the weights are in the checkpoint
    cfg = cfg.model_copy(update={"backbone": cfg.backbone.model_copy(update={"pretrained": None})})
    if not isinstance(payload.get("model"), dict):
        raise CheckpointError(f"{path}: checkpoint holds no weights (expected a 'model' state dict)")
    model = build_model(cfg)
    try:
        model.load_state_dict(payload["model"])
    except RuntimeError as exc:  # torch lists every misfit tensor; name the first
        first = str(exc).strip().splitlines()
        detail = next((line.strip() for line in first[1:] if line.strip()), first[0] if first else "")
        raise CheckpointError(f"{path}: weights do not fit the checkpoint's own config ({detail})") from None
    return model.to(device).eval(), payload.get("meta", {})


def export(model: V2IHD, path: Path, meta: dict) -> None:
    """The shipped form: config + weights + metadata (how it was made, its metrics)."""
    save_atomic(
        {
            "format": FORMAT,
            "version": 1,
            "config": model.cfg.model_dump(mode="json"),
            "model": model.state_dict(),
            "meta": meta,
        },
        path,
    )


def save_with_fitted(
    payload: dict, out: Path, name: str, module: torch.nn.Module, settings: dict, fitted: dict
) -> None:
    """Write ``payload`` (a read checkpoint) to ``out`` atomically with a part fitted after
    training: ``module``'s weights under "``name``.", its config section ``name`` = ``settings``
    and ``meta[name]`` = ``fitted``; an earlier fit of that part is replaced, everything else kept."""
    prefix = name + "."
    weights = {k: v for k, v in payload["model"].items() if not k.startswith(prefix)}
    weights.update({prefix + k: v for k, v in module.state_dict().items()})
    save_atomic(
        {
            "format": FORMAT,
            "version": payload.get("version", 1),
            "config": {**payload["config"], name: settings},
            "model": weights,
            "meta": {**payload.get("meta", {}), name: fitted},
        },
        out,
    )


def require_rsu_half(cfg: ModelConfig, path: str | Path, use: str) -> None:
    """CheckpointError when a network trained vehicle-only (train.mode v) is asked to ``use`` its
    RSU half, which never learned anything: its numbers would look like results and mean nothing."""
    if cfg.train.mode == "v":
        raise CheckpointError(
            f"{path}: trained vehicle-only (train.mode v), so its RSU half is untrained: "
            f"it cannot {use} (a vehicle-only run: --mode v / --no-rsu)"
        )
