"""The training/evaluation view of a dataset: samples encoded as tensors, with the RSU
present, absent (vehicle-only or a dropped link) or delayed (the RSU's previous frame)."""

from __future__ import annotations

import numpy as np
from torch.utils.data import Dataset

from shared.data.loader import V2IDataset
from shared.data.sample import Sample
from shared.model.config import ModelConfig
from shared.model.inputs import Encoded, encode, relevance_mask, rsu_line_masks


class MapDataset(Dataset):
    """mode: "v" (never RSU), "vi" (always), "vi-dropout" (when ``augment``, the RSU is dropped
    or one frame late at random; otherwise as "vi").

    Random draws depend on (seed, epoch, index) only, so a resumed run sees the same data.
    """

    def __init__(self, ds: V2IDataset, cfg: ModelConfig, mode: str, augment: bool, seed: int = 0) -> None:
        self.ds, self.cfg, self.mode, self.augment, self.seed = ds, cfg, mode, augment, seed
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
        t = self.cfg.train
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
            sample, front, images, self.cfg, rsu_views=views, rsu_relevance=relevance, rsu_lines=lines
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
