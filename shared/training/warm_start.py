"""``v2i train --init``: start a run from another checkpoint's network weights (a next stage).

The network may grow on the way (a BEV encoder, the RSU line head or the ground detail added to
a network trained without them) or change a setting no weight depends on (the RSU grid under IPM
or LSS, the RSU cameras' input size). Everything else must be the same network. The heads fitted
after training (shared/pipeline/) fit one network's outputs, so a new run never takes them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from shared.checkpoint import CheckpointError, read_checkpoint
from shared.model.config import NetworkConfig
from shared.model.v2i_hd import V2IHD

# Modules an --init may add to a network trained without them: (theirs, ours) -> whether the
# checkpoint's network has the module off and ours has it on. They start from scratch; every
# tensor the checkpoint has must still fit the new network. The way back is refused, even for
# the training-only RSU line head: an --init never drops weights.
GROWABLE: dict[str, Callable[[NetworkConfig, NetworkConfig], bool]] = {
    "bev_encoder": lambda theirs, ours: theirs.bev_encoder.blocks == 0 < ours.bev_encoder.blocks,
    "rsu_line_head": lambda theirs, ours: not theirs.rsu_line_head and ours.rsu_line_head,
    "ground_detail": lambda theirs, ours: theirs.ground_detail.width == 0 < ours.ground_detail.width,
}
# the modules each growable setting adds, where they are not named as the setting is
GROWN_MODULES: dict[str, tuple[str, ...]] = {"ground_detail": ("rsu_detail", "ego_detail")}
# Settings an --init may change where no weight depends on them: IPM and LSS sample the RSU
# grid cell by cell, so its extent and resolution are free (the convolutions after it then
# learn the new cell size); GKT's per-cell queries do not fit another grid and are refused.
# The RSU cameras' input size only changes how many pixels the shared backbone sees.
FREE_SETTINGS: dict[str, Callable[[NetworkConfig], bool]] = {
    "rsu_bev": lambda c: c.view_transform.kind in ("ipm", "lss"),
    "rsu_image_size": lambda c: True,
}


def warm_start(model: V2IHD, path: Path) -> list[dict]:
    """Load another run's network weights into ``model``; returns the lineage to record (that
    run's own lineage first). A CheckpointError names what does not fit."""
    ckpt = read_checkpoint(path)
    skip = {"backbone": {"pretrained"}}
    theirs, ours = ckpt.network.model_dump(exclude=skip), model.cfg.model_dump(exclude=skip)
    differ = sorted(k for k in ours if ours[k] != theirs.get(k))
    added = [k for k in differ if k in GROWABLE and GROWABLE[k](ckpt.network, model.cfg)]
    changed = [k for k in differ if k in FREE_SETTINGS and FREE_SETTINGS[k](model.cfg)]
    if len(added) + len(changed) < len(differ):
        raise CheckpointError(f"{path}: --init checkpoint is a different network (differs in {differ})")
    ours_state = model.state_dict()
    misfit = [k for k, v in ckpt.weights.items() if k in ours_state and ours_state[k].shape != v.shape]
    if misfit:
        raise CheckpointError(f"{path}: --init checkpoint's {misfit[:3]} do not fit this network's shapes")
    missing, unexpected = model.load_state_dict(ckpt.weights, strict=False)  # judged just below
    grown = {m for k in added for m in GROWN_MODULES.get(k, (k,))}
    stray = [k for k in missing if k.split(".")[0] not in grown] + list(unexpected)
    if stray:
        raise CheckpointError(f"{path}: --init checkpoint does not fit this network (e.g. {stray[:3]})")
    before = ckpt.meta.get("init_from", [])
    this = {"checkpoint": str(path), "command": ckpt.meta.get("command", ""), "steps": ckpt.meta.get("steps")}
    if added:
        this["added_modules"] = added
    if changed:
        this["changed_from"] = {k: theirs[k] for k in changed}
    return [*before, this]
