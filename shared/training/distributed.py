"""Data-parallel training across processes: what ``v2i train`` does under ``torchrun``.

``torchrun --nproc_per_node N [--nnodes M ...] -m shared.cli train ...`` starts N x M processes
and tells each its place (RANK, WORLD_SIZE, LOCAL_RANK); ``join_world`` reads them and joins the
process group: NCCL between GPUs, gloo between CPU processes. Without torchrun the world is one
process and nothing here talks to anyone.

The global batch (``train.batch_size``) is the unit of the schedule, whatever the world size: each
optimizer step takes the same samples, in the same order, as a single process would. Every step's
global batch is cut into world_size x accumulate micro-batches of ``micro_batch`` samples; process
r runs micro-batches r * accumulate ... (r + 1) * accumulate - 1 (``GlobalBatchSampler``), adds up
their gradients (``accumulate`` backward passes), and DistributedDataParallel averages the sums.
The set losses are divided by the global batch's GT count (``step_gt_share``), so the gradient is
that of the whole batch at once. A single process that accumulates the same micro-batches
computes the same step; batch norm statistics are those of each micro-batch either way.
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import Sampler

from shared.training.config import TrainConfig
from shared.training.device import pick_device


@dataclass(frozen=True)
class World:
    """This process's place among the training processes."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """The process that writes checkpoints, logs and progress."""
        return self.rank == 0


def world_of_environment() -> World:
    """The world torchrun describes in RANK / WORLD_SIZE / LOCAL_RANK; one process without them."""
    if "WORLD_SIZE" not in os.environ:
        return World()
    try:
        world = World(int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), int(os.environ["LOCAL_RANK"]))
    except (KeyError, ValueError):
        raise ValueError(
            "torchrun environment: RANK, WORLD_SIZE and LOCAL_RANK must all be whole numbers "
            "(start v2i train with torchrun, or with none of them set)"
        ) from None
    if not 0 <= world.rank < world.size:
        raise ValueError(f"torchrun environment: RANK {world.rank} is not in 0..WORLD_SIZE-1 ({world.size})")
    return world


@contextlib.contextmanager
def training_world(device: str | None) -> Iterator[tuple[World, torch.device]]:
    """This process's world and device for the length of a run: under torchrun it joins the
    process group (NCCL on CUDA, gloo on CPU) and trains on its own GPU (cuda:LOCAL_RANK); one
    process joins nothing and trains on ``device`` (``pick_device``)."""
    world = world_of_environment()
    several = world.size > 1
    if several and torch.cuda.is_available() and not (device or "").startswith("cpu"):
        device = f"cuda:{world.local_rank}"
    dev = pick_device(device)
    joined = several and not dist.is_initialized()
    if joined:
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    try:
        yield world, dev
    finally:
        if joined:
            dist.barrier()  # nobody leaves while rank 0 still writes the files the others wait on
            dist.destroy_process_group()


def micro_batching(t: TrainConfig, world: World) -> tuple[int, int]:
    """(micro_batch, accumulate): the samples of one forward pass on one process, and how many
    forward passes each process adds up per optimizer step. ValueError (one line) when the global
    batch does not split evenly."""
    per_process, left = divmod(t.batch_size, world.size)
    if left:
        raise ValueError(
            f"train.batch_size {t.batch_size} does not split evenly over {world.size} processes: "
            "make it a multiple of the world size"
        )
    micro = t.micro_batch or per_process
    if per_process % micro:
        raise ValueError(
            f"train.micro_batch {micro} does not divide the {per_process} samples a process takes "
            f"of each step's train.batch_size {t.batch_size} ({world.size} process(es))"
        )
    return micro, per_process // micro


def scaled_lr(t: TrainConfig) -> float:
    """The learning rate at the global batch ``batch_size``, from ``lr`` set for ``lr_batch``:
    "sqrt" multiplies it by sqrt(batch_size / lr_batch), the square-root rule for Adam-type
    optimizers; "linear" by batch_size / lr_batch (Goyal et al., for SGD); "none" keeps it."""
    ratio = t.batch_size / t.lr_batch
    return t.lr * {"sqrt": math.sqrt(ratio), "linear": ratio, "none": 1.0}[t.lr_scaling]


class GlobalBatchSampler(Sampler[list[int]]):
    """This process's micro-batches of a list of global batches (each a list of sample indices):
    of every global batch, micro-batches rank * accumulate ... (rank + 1) * accumulate - 1 of the
    contiguous cut into world_size * accumulate pieces of ``micro`` samples."""

    def __init__(self, batches: list[list[int]], world: World, micro: int, accumulate: int) -> None:
        self.batches, self.world, self.micro, self.accumulate = batches, world, micro, accumulate

    def __iter__(self) -> Iterator[list[int]]:
        share = self.micro * self.accumulate
        for batch in self.batches:
            mine = batch[self.world.rank * share : (self.world.rank + 1) * share]
            for j in range(self.accumulate):
                yield mine[j * self.micro : (j + 1) * self.micro]

    def __len__(self) -> int:
        return len(self.batches) * self.accumulate


def step_gt_share(micro_batches: list[dict], world: World, accumulate: int) -> float:
    """The GT count one micro-batch's set losses are divided by: the whole global batch's count
    over world_size x accumulate (>= 1 in all), so that the averaged, accumulated gradient is the
    gradient of the global batch's loss."""
    count = torch.tensor(float(sum(len(t["labels"]) for b in micro_batches for t in b["targets"])))
    if world.size > 1:
        dist.all_reduce(count)
    return max(float(count), 1.0) / (world.size * accumulate)


def mean_over_world(values: dict[str, float], world: World) -> dict[str, float]:
    """Each value averaged over the processes (the loss a single process would log)."""
    if world.size == 1 or not values:
        return values
    stacked = torch.tensor(list(values.values()), dtype=torch.float64)
    dist.all_reduce(stacked)
    return {k: float(v) / world.size for k, v in zip(values, stacked, strict=True)}


def all_gathered(value: object, world: World) -> list:
    """Every process's ``value``, rank order, on every process (e.g. their RNG states)."""
    values: list = [None] * world.size
    dist.all_gather_object(values, value)
    return values


def wrap(step: nn.Module, world: World, device: torch.device) -> nn.Module:
    """``step`` under DistributedDataParallel when the world has several processes. Unused
    parameters are expected: a micro-batch without an RSU message leaves the RSU half idle."""
    if world.size == 1:
        return step
    ids = [device.index] if device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(step, device_ids=ids, find_unused_parameters=True)
