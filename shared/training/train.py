"""`v2i train`: Hungarian-matched set training with the paper's optimizer and schedule.

AdamW, lr 2e-4 (backbone x0.1), weight decay 1e-4, multi-step decay by 1/3 at 70% and
90% of the steps, gradient clipping. A resumable checkpoint (``last.pt``) is written
atomically every ``save_every`` steps and at each epoch end; ``--resume`` continues from
the exact batch where a killed run stopped. ``--init`` starts a new schedule from another
run's weights (a next stage; it may add the BEV encoder or the RSU line head, or change the
RSU grid, see ``warm_start``), and the exported metadata records that lineage.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import DataLoader
from tqdm import tqdm

from shared.data.loader import V2IDataset
from shared.model.config import ModelConfig
from shared.model.decoder import TRAINING_ONLY
from shared.model.inputs import BATCH_TENSORS, collate
from shared.model.losses import SetCriterion
from shared.model.matcher import HungarianMatcher
from shared.model.v2i_hd import FITTED_PREFIXES, V2IHD, build_model
from shared.training.checkpoint import FORMAT, CheckpointError, config_of, export, read, save_atomic
from shared.training.data import MapDataset
from shared.training.device import pick_device
from shared.training.resume import resumed_total
from shared.wire.codec import DROPPED_LOGIT


def to_device(batch: dict, device: torch.device) -> dict:
    out = dict(batch)
    for k in (*BATCH_TENSORS, "rsu_present"):
        out[k] = batch[k].to(device, non_blocking=True)
    out["targets"] = [{k: v.to(device) for k, v in t.items()} for t in batch["targets"]]
    return out


def forward_batch(
    model: V2IHD,
    batch: dict,
    link: Callable[[Tensor], Tensor] | None = None,
    rsu_lines: bool | None = None,
) -> list[dict[str, Tensor]]:
    """Both halves on one machine: the RSU half only for the items that have roadside images.

    link: what happens to the RSU message on its way (e.g. a codec round trip), (B, C'+1, H, W) in and out.
    rsu_lines: also run the RSU line head (a model with one); None: in training only.
    """
    present = batch["rsu_present"]
    args = (batch["front"], batch["front_intrinsics"], batch["cam_from_ego"])
    if not bool(present.any()):
        return model(*args)
    idx = present.nonzero()[:, 0]
    part = model.encode_rsu(
        batch["rsu_images"][idx],
        batch["rsu_intrinsics"][idx],
        batch["rsu_cam_from_grid"][idx],
        batch["rsu_mask"][idx],
    )
    sent = part if link is None else link(part)
    message = sent.new_zeros((len(present), *sent.shape[1:]))
    message[idx] = sent
    outputs = model(*args, rsu_message=message, grid_from_ego=batch["grid_from_ego"], rsu_present=present)
    outputs[-1]["rsu_logit"], outputs[-1]["rsu_index"] = part[:, -1], idx  # (Bp, Hr, Wr), (Bp,)
    wanted = model.training if rsu_lines is None else rsu_lines  # a training-only head: evaluation skips it
    if wanted and model.rsu_line_head is not None:
        # from the message before the link, so that the cells a sparse link drops are taught too
        outputs[-1]["rsu_lines"] = model.rsu_lines(part)  # (Bp, K, Hr, Wr)
    return outputs


def sparse_link(prob: float, threshold: float) -> Callable[[Tensor], Tensor]:
    """Training stand-in for the sparsifying codec: with probability ``prob`` a message's cells
    below ``threshold`` confidence arrive as ``decode_tensor`` returns dropped cells (features
    0, confidence DROPPED_LOGIT), so the vehicle half learns to read sparsified messages."""
    floor = math.log(threshold / (1.0 - threshold))  # sigmoid(logit) >= threshold <=> logit >= floor

    def link(message: Tensor) -> Tensor:  # (B, C'+1, H, W) -> same
        hit = torch.rand(message.shape[0], device=message.device) < prob
        drop = (message[:, -1:] < floor) & hit[:, None, None, None]  # (B, 1, H, W)
        dropped = torch.zeros_like(message)
        dropped[:, -1] = DROPPED_LOGIT
        return torch.where(drop, dropped, message)

    return link


def bev_seg_loss(logits: Tensor, targets: list[dict], pos_weight: float) -> Tensor:
    """Auxiliary BCE on the fused BEV's per-class line masks; logits (B, K, He, We)."""
    mask = torch.stack([t["bev_mask"] for t in targets])
    weight = torch.tensor(pos_weight, device=logits.device)
    return F.binary_cross_entropy_with_logits(logits, mask, pos_weight=weight)


def rsu_relevance_loss(out: dict, targets: list[dict]) -> Tensor:
    """BCE of the RSU confidence logits (Bp, Hr, Wr) against where the map elements are."""
    mask = torch.stack([targets[int(i)]["rsu_relevance"] for i in out["rsu_index"]])
    return F.binary_cross_entropy_with_logits(out["rsu_logit"], mask)


def rsu_lines_loss(out: dict, targets: list[dict], pos_weight: float) -> Tensor:
    """BCE of the RSU line head (Bp, K, Hr, Wr) against each class's lines in the RSU grid."""
    mask = torch.stack([targets[int(i)]["rsu_lines"] for i in out["rsu_index"]])
    weight = torch.tensor(pos_weight, device=mask.device)
    return F.binary_cross_entropy_with_logits(out["rsu_lines"], mask, pos_weight=weight)


def repeated_targets(targets: list[dict], repeats: int) -> list[dict]:
    """Each item's GT elements (labels, points, closed) repeated ``repeats`` times, for the
    one-to-many group (OneToManyConfig)."""
    keys = ("labels", "points", "closed")
    return [{k: t[k].repeat(repeats, *([1] * (t[k].dim() - 1))) for k in keys} for t in targets]


def one_to_many_loss(
    criterion: SetCriterion, outputs: list[dict], targets: list[dict], repeats: int
) -> Tensor:
    """The criterion's total over every layer of the training-only query group, against the
    repeated GT; normalized by the repeated GT count, as the one-to-one loss is by its own."""
    layers = [{"pred_logits": o["o2m_logits"], "pred_points": o["o2m_points"]} for o in outputs]
    return criterion({**layers[-1], "aux_outputs": layers[:-1]}, repeated_targets(targets, repeats))["loss"]


def total_loss(cfg: ModelConfig, criterion: SetCriterion, outputs: list[dict], targets: list[dict]) -> dict:
    last = outputs[-1]
    losses = criterion({**last, "aux_outputs": outputs[:-1]}, targets)
    o2m = cfg.loss.one_to_many
    if o2m.weight > 0 and "o2m_logits" in last:
        losses["loss_o2m"] = o2m.weight * one_to_many_loss(criterion, outputs, targets, o2m.repeats)
        losses["loss"] = losses["loss"] + losses["loss_o2m"]
    if cfg.loss.seg > 0:
        losses["loss_seg"] = cfg.loss.seg * bev_seg_loss(last["bev_seg"], targets, cfg.loss.seg_pos_weight)
        losses["loss"] = losses["loss"] + losses["loss_seg"]
    if cfg.loss.rsu_relevance > 0 and "rsu_logit" in last:
        losses["loss_rsu"] = cfg.loss.rsu_relevance * rsu_relevance_loss(last, targets)
        losses["loss"] = losses["loss"] + losses["loss_rsu"]
    if cfg.loss.rsu_lines > 0 and "rsu_lines" in last:
        losses["loss_rsu_lines"] = cfg.loss.rsu_lines * rsu_lines_loss(last, targets, cfg.loss.seg_pos_weight)
        losses["loss"] = losses["loss"] + losses["loss_rsu_lines"]
    return losses


def build_criterion(cfg: ModelConfig) -> SetCriterion:
    w = cfg.loss
    matcher = HungarianMatcher(cls_weight=w.cls, pts_weight=w.pts)
    ego = cfg.ego_bev
    return SetCriterion(
        num_classes=3,
        matcher=matcher,
        cls_weight=w.cls,
        pts_weight=w.pts,
        dir_weight=w.dir,
        quality_m=w.quality_m,
        extent_m=(ego.front + ego.rear, ego.left + ego.right),
    )


def build_optimizer(model: V2IHD, cfg: ModelConfig, total_steps: int):
    t = cfg.train
    # the ResNet only: the FPN and the mixing conv start from random weights at any preset
    backbone = [p for p in model.backbone.body.parameters() if p.requires_grad]
    ids = {id(p) for p in backbone}
    rest = [p for p in model.parameters() if id(p) not in ids and p.requires_grad]
    opt = torch.optim.AdamW(
        [{"params": rest, "lr": t.lr}, {"params": backbone, "lr": t.lr * t.backbone_lr_mult}],
        lr=t.lr,
        weight_decay=t.weight_decay,
    )
    milestones = [int(m * total_steps) for m in t.milestones]

    def factor(step: int) -> float:
        warm = min(1.0, 1e-3 + step / t.warmup_steps) if t.warmup_steps else 1.0
        return warm * t.gamma ** sum(step >= m for m in milestones)

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, factor)


# Modules an --init may add to a checkpoint trained without them: (theirs, ours) -> whether the
# checkpoint's config has the module off and ours has it on. They start from scratch; every
# tensor the checkpoint has must still fit the new network. The way back is refused, even for
# the training-only RSU line head: an --init never drops weights.
GROWABLE: dict[str, Callable[[ModelConfig, ModelConfig], bool]] = {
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
FREE_SETTINGS: dict[str, Callable[[ModelConfig], bool]] = {
    "rsu_bev": lambda c: c.view_transform.kind in ("ipm", "lss"),
    "rsu_image_size": lambda c: True,
}


def warm_start(model: V2IHD, cfg: ModelConfig, path: Path) -> list[dict]:
    """Load another run's weights; returns the lineage to record (that run's metadata first)."""
    payload = read(path)
    # how it learns, not what it is; a rescorer or refiner fits one network's outputs, so a new run drops it
    skip = {
        "train": True,
        "loss": True,
        "rescorer": True,
        "refiner": True,
        "crossings": True,
        "placement_scorer": True,
        "backbone": {"pretrained"},
    }
    their_cfg = config_of(path, payload)
    theirs, ours = their_cfg.model_dump(exclude=skip), cfg.model_dump(exclude=skip)
    differ = sorted(k for k in ours if ours[k] != theirs.get(k))
    added = [k for k in differ if k in GROWABLE and GROWABLE[k](their_cfg, cfg)]
    changed = [k for k in differ if k in FREE_SETTINGS and FREE_SETTINGS[k](cfg)]
    if len(added) + len(changed) < len(differ):
        raise CheckpointError(f"{path}: --init checkpoint is a different network (differs in {differ})")
    ours_state = model.state_dict()
    # a training-only group of another size is not this run's: it is seeded afresh below
    state = {
        k: v
        for k, v in payload["model"].items()
        if not (k.startswith(TRAINING_ONLY) and k in ours_state and ours_state[k].shape != v.shape)
        and not k.startswith(FITTED_PREFIXES)
    }
    misfit = [k for k, v in state.items() if k in ours_state and ours_state[k].shape != v.shape]
    if misfit:
        raise CheckpointError(f"{path}: --init checkpoint's {misfit[:3]} do not fit this network's shapes")
    missing, unexpected = model.load_state_dict(state, strict=False)  # judged just below
    grown = {m for k in added for m in GROWN_MODULES.get(k, (k,))}
    # a one-to-many query group (loss.one_to_many) is training-only: it may start fresh, and an
    # --init file's group is dropped when this run has none
    fresh = {k for k in missing if k.startswith(TRAINING_ONLY)}
    unexpected = [k for k in unexpected if not k.startswith(TRAINING_ONLY)]
    stray = [k for k in missing if k.split(".")[0] not in grown and k not in fresh] + unexpected
    if stray:
        raise CheckpointError(f"{path}: --init checkpoint does not fit this network (e.g. {stray[:3]})")
    if fresh:
        model.decoder.seed_extra_instances()
    meta = payload.get("meta", {})
    before = meta.get("init_from", [])
    this = {"checkpoint": str(path), "command": meta.get("command", ""), "steps": meta.get("steps")}
    if added:
        this["added_modules"] = added
    if changed:
        this["changed_from"] = {k: theirs[k] for k in changed}
    return [*before, this]


def epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    return np.random.default_rng([seed, epoch, 7]).permutation(n).tolist()


def train(
    cfg: ModelConfig,
    data_dir: Path,
    out_dir: Path,
    resume: bool = False,
    device: str | None = None,
    max_steps: int | None = None,
    save_every: int = 200,
    progress: bool = True,
    command: str = "",
    stop_after: int | None = None,
    init: Path | None = None,
) -> Path | None:
    """Train and return the path of the exported model (``out_dir/model.pt``).

    max_steps shortens the whole schedule; stop_after interrupts it (as a kill would, after a
    checkpoint) without changing it, and returns None. init: a checkpoint whose weights
    start this run (the same network, or one ``warm_start`` may grow or regrid it into);
    optimizer and schedule start fresh.
    """
    t = cfg.train
    if cfg.rescorer.hidden > 0:
        raise ValueError("rescorer.hidden > 0: a rescorer is fitted after training (v2i rescore)")
    if cfg.refiner.width > 0:
        raise ValueError("refiner.width > 0: a refiner is fitted after training (v2i refine)")
    if cfg.crossings.width > 0:
        raise ValueError(
            "crossings.width > 0: a crossing refiner is fitted after training (v2i refine-crossings)"
        )
    if cfg.placement_scorer.fitted:
        raise ValueError(
            "placement_scorer.fitted: scores after placement are fitted after the refiners "
            "(v2i rescore-placed)"
        )
    torch.manual_seed(t.seed)
    dev = pick_device(device)
    dataset = MapDataset(V2IDataset(data_dir, split="train"), cfg, t.mode, augment=True, seed=t.seed)
    steps_per_epoch = len(dataset) // t.batch_size
    if steps_per_epoch == 0:
        raise ValueError(
            f"{data_dir}: {len(dataset)} train samples is fewer than one batch of {t.batch_size}"
        )
    total = t.epochs * steps_per_epoch if max_steps is None else min(max_steps, t.epochs * steps_per_epoch)
    last = out_dir / "last.pt"
    state = read(last) if resume and last.is_file() else None
    if state is not None:
        total = resumed_total(state, cfg, last, total, max_steps)
    model = build_model(cfg).to(dev)
    model.set_precision(t.precision)
    lineage = warm_start(model, cfg, init) if init is not None and state is None else []
    criterion = build_criterion(cfg)
    optimizer, scheduler = build_optimizer(model, cfg, total)
    epoch, step_in_epoch, step = 0, 0, 0
    history: list[dict] = []
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        epoch, step_in_epoch, step = state["epoch"], state["step_in_epoch"], state["step"]
        torch.set_rng_state(state["torch_rng"])
        if state.get("cuda_rng") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda_rng"])  # the GPU's dropout and link draws
        lineage, history = state.get("init_from", []), state.get("loss_history", [])

    def checkpoint() -> None:
        save_atomic(
            {
                "format": FORMAT,
                "version": 1,
                "config": cfg.model_dump(mode="json"),
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "epoch": epoch,
                "step_in_epoch": step_in_epoch,
                "step": step,
                "total": total,
                "torch_rng": torch.get_rng_state(),
                "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
                "init_from": lineage,
                "loss_history": history,
            },
            last,
        )

    bar = tqdm(total=total, initial=step, disable=not progress, unit="step", desc="train")
    start = time.perf_counter()
    link = sparse_link(t.rsu_sparse_prob, t.rsu_sparse_threshold) if t.mode == "vi-dropout" else None
    model.train()
    while step < total:
        dataset.epoch = epoch
        order = epoch_order(len(dataset), t.seed, epoch)[
            step_in_epoch * t.batch_size : steps_per_epoch * t.batch_size
        ]
        batches = [order[i : i + t.batch_size] for i in range(0, len(order), t.batch_size)]
        # its own generator: a loader drawing its base seed from the global RNG would shift the
        # dropout stream of a resumed run
        loader = DataLoader(
            dataset,
            batch_sampler=batches,
            collate_fn=collate,
            num_workers=t.workers,
            generator=torch.Generator().manual_seed(t.seed + epoch),
        )
        for batch in loader:
            batch = to_device(batch, dev)
            outputs = forward_batch(model, batch, link)
            losses = total_loss(cfg, criterion, outputs, batch["targets"])
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
            optimizer.step()
            scheduler.step()
            step, step_in_epoch = step + 1, step_in_epoch + 1
            shown = {
                k: round(float(losses[k].detach()), 3)
                for k in (
                    "loss",
                    "loss_cls",
                    "loss_pts",
                    "loss_dir",
                    "loss_seg",
                    "loss_rsu",
                    "loss_rsu_lines",
                    "loss_o2m",
                )
                if k in losses
            }
            bar.set_postfix(shown)
            bar.update(1)
            if step % 20 == 0:
                history.append({"step": step, **shown})
            if step % save_every == 0:
                checkpoint()
            if step >= total or (stop_after is not None and step >= stop_after):
                break
        if step_in_epoch >= steps_per_epoch:
            epoch, step_in_epoch = epoch + 1, 0
        checkpoint()
        if stop_after is not None and step >= stop_after:
            bar.close()
            return None
    bar.close()
    meta = {
        "command": command,
        "steps": step,
        "epochs": round(step / steps_per_epoch, 2),
        "train_samples": len(dataset),
        "seconds_this_run": round(time.perf_counter() - start, 1),
        "device": str(dev),
        "init_from": lineage,
        "loss_history": history,
    }
    export(model, out_dir / "model.pt", meta)
    return out_dir / "model.pt"
