"""`v2i average`: the uniform weight average of checkpoints fine-tuned from one parent.

Fine-tunes of one file on different data land near each other in weight space, and their mean
often scores above each of them ("model soups", Wortsman et al. 2022): it averages out the
noise each short run picked up from its own samples. Only networks of one architecture can be
averaged; the first file's training record describes the result, whose metadata also records
its sources. Float tensors (weights, BatchNorm statistics) are averaged; integer ones
(BatchNorm's batch counters) come from the first file. The heads fitted after training fit one
network's outputs, not their average's: the average has none.
"""

from __future__ import annotations

from pathlib import Path

import torch

from shared.checkpoint import Checkpoint, CheckpointError, read_checkpoint, write_checkpoint


def source(path: Path, ckpt: Checkpoint) -> dict:
    """What the average's metadata keeps of one source: where it was and how it was made."""
    return {
        "checkpoint": str(path),
        **{k: ckpt.meta[k] for k in ("command", "steps", "init_from") if k in ckpt.meta},
    }


def average_state(paths: list[Path]) -> tuple[Checkpoint, dict[str, torch.Tensor], list[dict]]:
    """-> (the first file, the averaged network weights, each file's ``source``). A
    CheckpointError names the file and what differs when the files are not one architecture."""
    if len(paths) < 2:
        raise CheckpointError(f"averaging needs at least two checkpoints, got {len(paths)}")
    first = read_checkpoint(paths[0])
    state = first.weights
    total = {k: v.double() for k, v in state.items() if v.is_floating_point()}
    sources = [source(paths[0], first)]
    for path in paths[1:]:
        other = read_checkpoint(path)
        sources.append(source(path, other))
        arch, theirs = first.network.model_dump(), other.network.model_dump()
        differ = sorted(k for k in arch.keys() | theirs.keys() if arch.get(k) != theirs.get(k))
        if differ:
            raise CheckpointError(
                f"{path}: another network than {paths[0]} (its network config differs in {', '.join(differ)})"
            )
        if other.weights.keys() != state.keys():
            missing = sorted(state.keys() ^ other.weights.keys())[0]
            raise CheckpointError(f"{path}: weight {missing!r} is in one file and not the other")
        for key in total:
            if other.weights[key].shape != state[key].shape:
                raise CheckpointError(
                    f"{path}: weight {key!r} has shape {tuple(other.weights[key].shape)}, "
                    f"{paths[0]} has {tuple(state[key].shape)}"
                )
            total[key] += other.weights[key].double()
    averaged = {k: (total[k] / len(paths)).to(v.dtype) if k in total else v for k, v in state.items()}
    return first, averaged, sources


def average_checkpoints(paths: list[Path], out: Path, command: str) -> Path:
    """Write the average of ``paths`` to ``out`` (atomically), without fitted heads."""
    first, averaged, sources = average_state(paths)
    meta = {"command": command, "averaged_from": sources}
    write_checkpoint(Checkpoint(first.network, averaged, first.training, meta=meta), out)
    return out
