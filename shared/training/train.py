"""`v2i train`: Hungarian-matched set training with the paper's optimizer and schedule.

AdamW, lr 2e-4 (backbone x0.1), weight decay 1e-4, multi-step decay by 1/3 at 70% and
90% of the steps, gradient clipping. A resumable checkpoint (``last.pt``) is written
atomically every ``save_every`` steps and at each epoch end; ``--resume`` continues from
the exact batch where a killed run stopped. ``--init`` starts a new schedule from another
run's weights (a next stage; it may add the BEV encoder or the RSU line head, or change the
RSU grid, see ``warm_start``), and the exported metadata records that lineage.
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader
from tqdm import tqdm

from shared.checkpoint import Checkpoint, read_payload, write_checkpoint
from shared.data.loader import V2IDataset
from shared.model.inputs import collate
from shared.model.losses import SetCriterion
from shared.model.v2i_hd import V2IHD, build_network
from shared.training.config import RunConfig, TrainConfig
from shared.training.criterion import build_criterion, total_loss
from shared.training.data import BatchForward, MapDataset, to_device
from shared.training.distributed import (
    GlobalBatchSampler,
    World,
    all_gathered,
    mean_over_world,
    micro_batching,
    scaled_lr,
    step_gt_share,
    training_world,
    wrap,
)
from shared.training.resume import resumed_total
from shared.training.warm_start import warm_start
from shared.wire.codec import DROPPED_LOGIT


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


def build_optimizer(model: V2IHD, t: TrainConfig, total_steps: int):
    # the ResNet only: the FPN and the mixing conv start from random weights at any preset
    backbone = [p for p in model.backbone.body.parameters() if p.requires_grad]
    ids = {id(p) for p in backbone}
    rest = [p for p in model.parameters() if id(p) not in ids and p.requires_grad]
    lr = scaled_lr(t)
    opt = torch.optim.AdamW(
        [{"params": rest, "lr": lr}, {"params": backbone, "lr": lr * t.backbone_lr_mult}],
        lr=lr,
        weight_decay=t.weight_decay,
    )
    milestones = [int(m * total_steps) for m in t.milestones]

    def factor(step: int) -> float:
        warm = min(1.0, 1e-3 + step / t.warmup_steps) if t.warmup_steps else 1.0
        return warm * t.gamma ** sum(step >= m for m in milestones)

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, factor)


def epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    return np.random.default_rng([seed, epoch, 7]).permutation(n).tolist()


SHOWN_LOSSES = ("loss", "loss_cls", "loss_pts", "loss_dir", "loss_seg", "loss_rsu", "loss_rsu_lines")


def per_rank_seed(seed: int, rank: int, step: int = 0) -> int:
    """A torch seed of its own for each process (rank 0 at step 0 keeps the run's seed, so one
    process draws what it always drew)."""
    if rank == 0 and step == 0:
        return seed
    return int(np.random.SeedSequence([seed, rank, step]).generate_state(1)[0])


def restore_rng(state: dict, world: World, seed: int) -> None:
    """Each process's random streams as the checkpoint left them; on another world size, new
    per-rank seeds (the samples, batches, optimizer and schedule still continue exactly)."""
    saved = state.get("rank_rng") or [{"cpu": state["torch_rng"], "cuda": state.get("cuda_rng")}]
    if len(saved) != world.size:
        torch.manual_seed(per_rank_seed(seed, world.rank, state["step"]))
        if world.main:
            print(
                f"resumed on {world.size} processes, the run was on {len(saved)}: the same samples, "
                "batches, optimizer state and schedule; dropout and link draws restart from new "
                "per-process seeds",
                file=sys.stderr,
            )
        return
    mine = saved[world.rank]
    torch.set_rng_state(mine["cpu"])
    cuda = mine.get("cuda")
    if cuda is not None and torch.cuda.is_available():
        if isinstance(cuda, list):  # files of one process: every GPU's state
            torch.cuda.set_rng_state_all(cuda)
        else:
            torch.cuda.set_rng_state(cuda)  # the GPU's dropout and link draws


def rng_state(dev: torch.device) -> dict:
    cuda = torch.cuda.get_rng_state(dev) if dev.type == "cuda" else None
    return {"cpu": torch.get_rng_state(), "cuda": cuda}


def train(
    cfg: RunConfig,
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
    optimizer and schedule start fresh. Under torchrun, every process calls this and trains
    its share of each global batch (shared/training/distributed.py); rank 0 writes the files.
    """
    with training_world(device) as (world, dev):
        t = cfg.train
        torch.manual_seed(t.seed)  # the same initial weights in every process
        _, accumulate = micro_batching(t, world)  # refused here, before anything loads
        train_split = V2IDataset(data_dir, split="train")
        # uint8 images through the loader, normalized on the device: a quarter of the bytes to
        # make, pad, collate and copy (at 1920 x 1080 most of a sample's loading time)
        dataset = MapDataset(
            train_split, cfg.network, t.mode, augment=True, seed=t.seed, link=t, raw_images=True
        )
        steps_per_epoch = len(dataset) // t.batch_size
        if steps_per_epoch == 0:
            raise ValueError(
                f"{data_dir}: {len(dataset)} train samples is fewer than one batch of {t.batch_size}"
            )
        total = t.epochs * steps_per_epoch
        total = total if max_steps is None else min(max_steps, total)
        last = out_dir / "last.pt"
        state = read_payload(last) if resume and last.is_file() else None
        if state is not None:
            total = resumed_total(state, cfg, last, total, max_steps)
        model = build_network(cfg.network).to(dev)
        model.set_precision(t.precision)
        lineage = warm_start(model, init) if init is not None and state is None else []
        criterion = build_criterion(cfg.loss)
        optimizer, scheduler = build_optimizer(model, t, total)
        epoch, step_in_epoch, step = 0, 0, 0
        history: list[dict] = []
        if state is not None:
            model.load_state_dict(state["network"]["weights"])
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            epoch, step_in_epoch, step = state["epoch"], state["step_in_epoch"], state["step"]
            restore_rng(state, world, t.seed)
            lineage, history = state.get("init_from", []), state.get("loss_history", [])
        elif world.rank:
            torch.manual_seed(per_rank_seed(t.seed, world.rank))

        training = {"loss": cfg.loss.model_dump(mode="json"), "train": t.model_dump(mode="json")}

        def checkpoint() -> None:
            states = [rng_state(dev)] if world.size == 1 else all_gathered(rng_state(dev), world)
            if not world.main:
                return
            write_checkpoint(
                Checkpoint(cfg.network, model.state_dict(), training),
                last,
                **{
                    "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(),
                    "epoch": epoch,
                    "step_in_epoch": step_in_epoch,
                    "step": step,
                    "total": total,
                    "world_size": world.size,
                    "rank_rng": states,
                    "init_from": lineage,
                    "loss_history": history,
                },
            )

        shown_here = progress and world.main
        bar = tqdm(total=total, initial=step, disable=not shown_here, unit="step", desc="train")
        start = time.perf_counter()
        link = sparse_link(t.rsu_sparse_prob, t.rsu_sparse_threshold) if t.mode == "vi-dropout" else None
        runner = wrap(BatchForward(model, link), world, dev)
        model.train()
        while step < total:
            loader = epoch_loader(dataset, t, epoch, world, dev, first_step=step_in_epoch)
            for micro_batches in batched(loader, accumulate):
                shown = mean_over_world(
                    train_step(runner, model, criterion, cfg, optimizer, micro_batches, world, dev), world
                )
                scheduler.step()
                step, step_in_epoch = step + 1, step_in_epoch + 1
                shown = {k: round(v, 3) for k, v in shown.items()}
                bar.set_postfix(shown)
                bar.update(1)
                if step % 20 == 0 or step == total:  # and the last step's, for short runs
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
        if not world.main:
            return out_dir / "model.pt"
        meta = {
            "command": command,
            "steps": step,
            "epochs": round(step / steps_per_epoch, 2),
            "train_samples": len(dataset),
            "seconds_this_run": round(time.perf_counter() - start, 1),
            "device": str(dev),
            "processes": world.size,
            "init_from": lineage,
            "loss_history": history,
        }
        exported = Checkpoint(cfg.network, model.state_dict(), training, meta=meta)
        write_checkpoint(exported, out_dir / "model.pt")
        return out_dir / "model.pt"


def epoch_loader(
    dataset: MapDataset,
    t: TrainConfig,
    epoch: int,
    world: World,
    device: torch.device,
    first_step: int = 0,
    workers: int | None = None,
) -> DataLoader:
    """This process's micro-batches of epoch ``epoch`` from its step ``first_step`` on: the
    epoch's whole global batches in ``epoch_order``, split by ``GlobalBatchSampler``, on
    ``workers`` loader processes (default train.workers)."""
    dataset.epoch = epoch
    micro, accumulate = micro_batching(t, world)
    steps = len(dataset) // t.batch_size
    order = epoch_order(len(dataset), t.seed, epoch)[first_step * t.batch_size : steps * t.batch_size]
    batches = [order[i : i + t.batch_size] for i in range(0, len(order), t.batch_size)]
    return DataLoader(
        dataset,
        batch_sampler=GlobalBatchSampler(batches, world, micro, accumulate),
        collate_fn=collate,
        num_workers=t.workers if workers is None else workers,
        pin_memory=device.type == "cuda",  # page-locked batches: copies to the GPU overlap its work
        # its own generator: a loader drawing its base seed from the global RNG would shift the
        # dropout stream of a resumed run
        generator=torch.Generator().manual_seed(t.seed + epoch),
    )


def batched(loader: DataLoader, size: int) -> Iterator[list[dict]]:
    """The loader's micro-batches in groups of ``size``: one optimizer step's."""
    group: list[dict] = []
    for batch in loader:
        group.append(batch)
        if len(group) == size:
            yield group
            group = []


def train_step(
    runner: torch.nn.Module,
    model: V2IHD,
    criterion: SetCriterion,
    cfg: RunConfig,
    optimizer: torch.optim.Optimizer,
    micro_batches: list[dict],
    world: World,
    dev: torch.device,
) -> dict[str, float]:
    """One optimizer step over this process's micro-batches of a global batch -> the losses of
    its share (each averaged over its micro-batches)."""
    t = cfg.train
    accumulate = len(micro_batches)
    num_gt = step_gt_share(micro_batches, world, accumulate)
    shown: dict[str, float] = {}
    optimizer.zero_grad(set_to_none=True)
    for j, batch in enumerate(micro_batches):
        batch = to_device(batch, dev)
        # the processes average their gradients after the last micro-batch only
        syncing = j == accumulate - 1 or world.size == 1
        with contextlib.nullcontext() if syncing else runner.no_sync():
            outputs = runner(batch)
            losses = total_loss(cfg.loss, criterion, outputs, batch["targets"], num_gt)
            (losses["loss"] / accumulate).backward()
        for k in SHOWN_LOSSES:
            if k in losses:
                shown[k] = shown.get(k, 0.0) + float(losses[k].detach()) / accumulate
    torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
    optimizer.step()
    return shown
