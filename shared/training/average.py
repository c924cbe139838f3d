"""`v2i average`: the uniform weight average of checkpoints fine-tuned from one parent.

Fine-tunes of one file on different data land near each other in weight space, and their mean
often scores above each of them ("model soups", Wortsman et al. 2022): it averages out the
noise each short run picked up from its own 3200 samples. Only networks of one architecture
can be averaged; the first file's config and metadata describe the result, which also records
its sources. Float tensors (weights, BatchNorm statistics) are averaged; integer ones
(BatchNorm's batch counters) come from the first file. An average is a file to run, not to go
on training, so the training-only one-to-many query group (loss.one_to_many) is left out of it
and of its config; a run started from it with the group seeds a fresh one. So is a fitted
rescorer (shared/model/rescorer.py): it fits one network's outputs, not their average's.
"""

from __future__ import annotations

from pathlib import Path

import torch

from shared.model.config import (
    CrossingsConfig,
    OneToManyConfig,
    PlacementScorerConfig,
    RefinerConfig,
    RescorerConfig,
)
from shared.model.decoder import TRAINING_ONLY
from shared.model.v2i_hd import FITTED_PREFIXES
from shared.training.checkpoint import FORMAT, CheckpointError, config_of, read, save_atomic


def architecture(path: Path, payload: dict) -> dict:
    """The parts of a checkpoint's config that shape its weights (everything but training and
    loss settings, which an average may mix)."""
    return config_of(path, payload).model_dump(
        mode="json", exclude={"train", "loss", "rescorer", "refiner", "crossings", "placement_scorer"}
    )


def source(path: Path, payload: dict) -> dict:
    """What the average's metadata keeps of one source: where it was and how it was made."""
    meta = payload.get("meta", {})
    return {"checkpoint": str(path), **{k: meta[k] for k in ("command", "steps", "init_from") if k in meta}}


def inference_weights(payload: dict) -> dict[str, torch.Tensor]:
    """A checkpoint's weights without those only training uses and without the parts fitted
    after training: rescorer, refiner, crossing refiner (each was fitted to one network's outputs)."""
    return {k: v for k, v in payload["model"].items() if not k.startswith((*TRAINING_ONLY, *FITTED_PREFIXES))}


def average_state(paths: list[Path]) -> tuple[dict, dict[str, torch.Tensor], list[dict]]:
    """-> (the first file's payload, the averaged state dict, each file's ``source``). A
    CheckpointError names the file and what differs when the files are not one architecture."""
    if len(paths) < 2:
        raise CheckpointError(f"averaging needs at least two checkpoints, got {len(paths)}")
    first = read(paths[0])
    arch, state = architecture(paths[0], first), inference_weights(first)
    total = {k: v.double() for k, v in state.items() if v.is_floating_point()}
    sources = [source(paths[0], first)]
    for path in paths[1:]:
        payload = read(path)
        sources.append(source(path, payload))
        theirs = architecture(path, payload)
        differ = sorted(k for k in arch.keys() | theirs.keys() if arch.get(k) != theirs.get(k))
        if differ:
            raise CheckpointError(
                f"{path}: another network than {paths[0]} (its model config differs in {', '.join(differ)})"
            )
        other = inference_weights(payload)
        if other.keys() != state.keys():
            missing = sorted(state.keys() ^ other.keys())[0]
            raise CheckpointError(f"{path}: weight {missing!r} is in one file and not the other")
        for key in total:
            if other[key].shape != state[key].shape:
                raise CheckpointError(
                    f"{path}: weight {key!r} has shape {tuple(other[key].shape)}, "
                    f"{paths[0]} has {tuple(state[key].shape)}"
                )
            total[key] += other[key].double()
    averaged = {k: (total[k] / len(paths)).to(v.dtype) if k in total else v for k, v in state.items()}
    return first, averaged, sources


def average_checkpoints(paths: list[Path], out: Path, command: str) -> Path:
    """Write the average of ``paths`` to ``out`` (atomically), in the shipped form."""
    first, averaged, sources = average_state(paths)
    meta = {"command": command, "averaged_from": sources}
    config = dict(first["config"])
    if "loss" in config:  # the group's weights were left out (inference_weights)
        config["loss"] = {**config["loss"], "one_to_many": OneToManyConfig().model_dump(mode="json")}
    config["rescorer"] = RescorerConfig().model_dump(mode="json")
    config["refiner"] = RefinerConfig().model_dump(mode="json")
    config["crossings"] = CrossingsConfig().model_dump(mode="json")
    config["placement_scorer"] = PlacementScorerConfig().model_dump(mode="json")
    payload = {"format": FORMAT, "version": first.get("version", 1), "config": config}
    save_atomic({**payload, "model": averaged, "meta": meta}, out)
    return out
