"""The training/evaluation view of a dataset: samples encoded as tensors, with the RSU
present, absent (vehicle-only or a dropped link) or delayed (the RSU's previous frame); and a
batch through both halves of the network on one machine (``forward_batch``)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import Dataset

from shared.data.loader import V2IDataset
from shared.data.sample import Sample
from shared.model.config import NetworkConfig
from shared.model.inputs import BATCH_TENSORS, Encoded, encode, normalized, relevance_mask, rsu_line_masks
from shared.model.v2i_hd import V2IHD
from shared.training.config import TrainConfig


class MapDataset(Dataset):
    """mode: "v" (never RSU), "vi" (always), "vi-dropout" (when ``augment``, the RSU is dropped
    or one frame late at random, with ``link``'s probabilities; otherwise as "vi").

    Random draws depend on (seed, epoch, index) only, so a resumed run sees the same data.
    """

    def __init__(
        self,
        ds: V2IDataset,
        cfg: NetworkConfig,
        mode: str,
        augment: bool,
        seed: int = 0,
        link: TrainConfig | None = None,
        raw_images: bool = False,
    ) -> None:
        self.ds, self.cfg, self.mode, self.augment, self.seed = ds, cfg, mode, augment, seed
        self.raw_images = raw_images  # uint8 images, normalized on the device by to_device
        self.link = link or TrainConfig()
        self.epoch = 0
        self._rsu_targets: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.ds)

    def rsu_source(self, i: int, sample: Sample) -> Sample | None:
        """Whose roadside images this item uses: its own, the previous frame's, or none."""
        if self.mode == "v":
            return None
        if self.mode != "vi-dropout" or not self.augment:
            return sample
        t = self.link
        draw = np.random.default_rng([self.seed, self.epoch, i]).random()
        if draw < t.rsu_drop_prob:
            return None
        if draw < t.rsu_drop_prob + t.rsu_delay_prob and i > 0:
            previous = self.ds[i - 1]
            if previous.sequence == sample.sequence:
                return previous
        return sample

    def __getitem__(self, i: int) -> Encoded:
        sample = self.ds[i]
        source = self.rsu_source(i, sample)
        views = [r.view for r in source.roadside] if source is not None else []
        images = [self.ds.load_image(v) for v in views]
        relevance, lines = self.rsu_targets(sample) if views and sample.rsu_grids else (None, None)
        front = self.ds.load_image(sample.front)
        return encode(
            sample,
            front,
            images,
            self.cfg,
            rsu_views=views,
            rsu_relevance=relevance,
            rsu_lines=lines,
            raw=self.raw_images,
        )

    def rsu_targets(self, sample: Sample) -> tuple[np.ndarray, np.ndarray | None]:
        """The RSU targets of the sample's intersection, fixed in the world and made once:
        relevance_mask (Hr, Wr) and, for a network with the RSU line head, rsu_line_masks (K, Hr, Wr)."""
        key = sample.intersection
        if key not in self._rsu_targets:
            grid = self.cfg.rsu_bev.to_grid()
            world_map = self.ds.world_map(key)
            world_from_grid = sample.rsu_grids[0].world_from_grid
            lines = rsu_line_masks(world_map, grid, world_from_grid) if self.cfg.rsu_line_head else None
            self._rsu_targets[key] = (relevance_mask(world_map, grid, world_from_grid), lines)
        return self._rsu_targets[key]


def to_device(batch: dict, device: torch.device) -> dict:
    """The batch's tensors on ``device``; raw (uint8) images normalized there, the RSU's padding
    slots zero as ``rsu_inputs`` pads them."""
    out = dict(batch)
    for k in (*BATCH_TENSORS, "rsu_present"):
        out[k] = batch[k].to(device, non_blocking=True)
    if out["front"].dtype == torch.uint8:
        out["front"] = normalized(out["front"])
        slots = out["rsu_mask"].to(torch.float32)[:, :, None, None, None]  # (B, Nr, 1, 1, 1)
        out["rsu_images"] = normalized(out["rsu_images"]) * slots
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


class BatchForward(nn.Module):
    """``forward_batch`` as a module's forward, so that DistributedDataParallel can wrap a whole
    training forward (both halves, the link between them): batch -> per-layer outputs."""

    def __init__(self, model: V2IHD, link: Callable[[Tensor], Tensor] | None = None) -> None:
        super().__init__()
        self.model, self.link = model, link

    def forward(self, batch: dict) -> list[dict[str, Tensor]]:
        return forward_batch(self.model, batch, self.link)
