"""``MapPipeline``: the one place where the network and the stages after it are put together.

One frame's path on the vehicle, as ``MapPipeline.maps`` runs it after ``V2IHD.decode_map``::

    outputs of decode_map (per decoder layer: pred_logits (B, N, K), pred_points (B, N, Nv, 2), ...)
      -> pair_scores      (B, N, K)  class probability, line evidence or the fitted rescorer
      -> kept             per frame the ``keep`` best (element, score) pairs, best first
      -> placed           crossings as rectangles, the rest moved along their normals, from the
                          front image and the RSU's ground tile; (E, 2) cues of how sure each is
      -> placement scores the placed elements scored again from those cues, best first again
      -> remembered       the drive's earlier maps carried in (the map memory)
    = per frame [(MapElement in ego metres, score), ...]

Which stages run, and how, is a ``PipelineConfig`` (a profile); the heads fitted after training
are ``Heads``. The vehicle service, ``v2i evaluate``, the benchmarks and ``v2i fit`` all build a
``MapPipeline``; the fitters run it up to the stage they fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from shared.geometry import BevGrid, Pose
from shared.map_elements import MapClass, MapElement
from shared.metrics.chamfer_ap import FrameVectors
from shared.model.config import NetworkConfig
from shared.model.v2i_hd import V2IHD
from shared.pipeline.config import HeadsConfig, PipelineConfig, require_heads
from shared.pipeline.crossing_refiner import CrossingRefiner
from shared.pipeline.ground_tile import TileView, tile_grid
from shared.pipeline.map_memory import MapMemory
from shared.pipeline.placement_scorer import PlacementScorer
from shared.pipeline.rescorer import Rescorer, num_features, pair_features
from shared.pipeline.scores import line_scores, top_elements
from shared.pipeline.strip_refiner import StripRefiner, for_inference

ScoredMap = list[tuple[MapElement, float]]  # one frame's elements (ego metres) and scores, best first
Camera = tuple[Tensor, Tensor, Tensor]  # one frame's front image (3, H, W), intrinsics (3, 3), cam_from_ego


class Heads(nn.Module):
    """The heads fitted after training (``HeadsConfig``): each None where it was not fitted."""

    def __init__(self, cfg: HeadsConfig, network: NetworkConfig) -> None:
        super().__init__()
        self.cfg = cfg
        r, s, x = cfg.rescorer, cfg.strip_refiner, cfg.crossing_refiner
        features = num_features(network.backbone.channels, r.network_features) if r else 0
        self.rescorer = Rescorer(r.hidden, features) if r else None
        tile = s is not None and s.rsu_tile_m > 0
        self.strip_refiner = StripRefiner(s.width, s.points, s.reach_m, s.step_m, tile) if s else None
        ring = cfg.ring_points
        self.crossing_refiner = CrossingRefiner(x.width, x.points, x.reach_m, x.step_m, ring) if x else None
        self.placement_scorer = PlacementScorer() if cfg.placement_scorer else None


@dataclass(frozen=True)
class DrivePosition:
    """Where a frame lies in its drive, for the map memory: the drive, the frame's index in it and
    the ego pose (world_from_ego)."""

    drive: str
    frame: int
    world_from_ego: Pose


@dataclass
class FrameInputs:
    """What the stages read besides the network's outputs, for a batch of B frames: which have an
    RSU message (B,) bool, their front cameras (front (B, 3, H, W), front_intrinsics (B, 3, 3),
    cam_from_ego (B, 4, 4), as ``front_inputs`` makes them), their RSU ground tiles (None where the
    link brought none) and, for the map memory, where each lies in its drive."""

    rsu_present: Tensor
    front: Tensor
    front_intrinsics: Tensor
    cam_from_ego: Tensor
    tiles: list[TileView | None]
    drives: list[DrivePosition] | None = None

    @classmethod
    def of_batch(
        cls,
        batch: dict,
        tiles: list[TileView | None] | None = None,
        drives: list[DrivePosition] | None = None,
    ) -> FrameInputs:
        """A collated batch (``collate``) -> its inputs; tiles None: no frame has one."""
        cams = (batch[k] for k in ("front", "front_intrinsics", "cam_from_ego"))
        tiles = [None] * len(batch["rsu_present"]) if tiles is None else tiles
        return cls(batch["rsu_present"], *cams, tiles, drives)

    def camera(self, i: int) -> Camera:
        return self.front[i], self.front_intrinsics[i], self.cam_from_ego[i]


def tile_cells(network: NetworkConfig, heads: HeadsConfig) -> BevGrid | None:
    """The cells of the RSU ground tile the fitted refiners read (None: they read none)."""
    return tile_grid(network.rsu_bev.to_grid(), heads.tile_m) if heads.tile_m > 0 else None


class MapPipeline:
    """The network and its post stages for one profile; ``maps`` after ``decode_map``, ``frame``
    for one frame from its ego BEV."""

    def __init__(self, network: V2IHD, heads: Heads, cfg: PipelineConfig) -> None:
        require_heads(cfg, heads.cfg)
        self.network, self.heads, self.cfg = network, heads, cfg
        self.grid: BevGrid = network.cfg.ego_bev.to_grid()  # where the vector maps are drawn
        self.memory = MapMemory(cfg.memory, self.grid) if cfg.memory is not None else None
        # the refiners as inference runs them (folded batch norms, channels-last): the fitted
        # modules in ``heads`` stay as they are, for fitting and saving
        self.crossing_refiner = for_inference(heads.crossing_refiner) if cfg.crossing_passes else None
        self.strip_refiner = for_inference(heads.strip_refiner) if cfg.strip_passes else None
        self.drive: str | None = None  # the drive the memory holds

    @property
    def tile_grid(self) -> BevGrid | None:
        """The cells of the RSU ground tile this profile's refiners read (None: they read none)."""
        return tile_cells(self.network.cfg, self.heads.cfg) if self.cfg.places else None

    @property
    def scoring(self) -> str:
        """How the pairs are scored, as reports name it."""
        if self.cfg.scores == "line_evidence":
            return f"line evidence ** {self.cfg.line_power}"
        return self.cfg.scores

    @torch.no_grad()
    def frame(
        self,
        ego: Tensor,
        inputs: FrameInputs,
        rsu_message: Tensor | None = None,
        grid_from_ego: Tensor | None = None,
    ) -> ScoredMap:
        """One frame: its ego BEV (1, C, He, We) (``encode_ego``), its inputs, the RSU message
        (1, C' + 1, Hr, Wr) and grid_from_ego (1, 4, 4) where one is fused -> its scored map."""
        outputs = self.network.decode_map(ego, rsu_message, grid_from_ego)
        return self.maps(outputs, inputs)[0]

    @torch.no_grad()
    def maps(self, outputs: list[dict[str, Tensor]], inputs: FrameInputs) -> list[ScoredMap]:
        """``decode_map``'s outputs for B frames and their inputs -> each frame's scored map."""
        out = []
        for i, (items, cues) in enumerate(self.placed_maps(outputs, inputs)):
            if self.cfg.placement_scores:
                items = self.heads.placement_scorer.rescored(items, cues)
            if self.memory is not None:
                items = self.remembered(items, inputs.drives[i])
            out.append(items)
        return out

    def placed_maps(
        self, outputs: list[dict[str, Tensor]], inputs: FrameInputs
    ) -> list[tuple[ScoredMap, Tensor]]:
        """The stages up to the refiners -> each frame's kept pairs, the best ``place_top_k``
        placed, and (placed, 2) how sure each placement is (``placement_cues``)."""
        scores = self.pair_scores(outputs, inputs.rsu_present)
        kept = top_elements(scores, outputs[-1]["pred_points"], self.grid, self.cfg.keep)
        if not self.cfg.places:
            return [(items, torch.zeros(0, 2)) for items in kept]
        return [self.placed(items, inputs.camera(i), inputs.tiles[i]) for i, items in enumerate(kept)]

    def pair_scores(self, outputs: list[dict[str, Tensor]], rsu_present: Tensor) -> Tensor:
        """The decoder's per-layer outputs, rsu_present (B,) bool -> (B, N, K) the score of each
        (instance, class) pair."""
        last = outputs[-1]
        if self.cfg.scores == "rescorer":
            r = self.heads.cfg.rescorer
            features, _ = pair_features(outputs, self.grid, rsu_present, r.line_power, r.network_features)
            return self.heads.rescorer.scores(features)
        power = self.cfg.line_power if self.cfg.scores == "line_evidence" else 0.0
        return line_scores(last["pred_logits"], last["pred_points"], last["bev_seg"], power)

    def placed(self, items: ScoredMap, camera: Camera, tile: TileView | None) -> tuple[ScoredMap, Tensor]:
        """One frame's kept pairs, best first -> the same with the best ``place_top_k`` (0: all)
        placed, and their (placed, 2) cues: crossings by the crossing refiner, the other classes
        by the strip refiner (each where its profile passes are > 0)."""
        k = self.cfg.place_top_k
        best = items[:k] if k > 0 else items
        elements = [e for e, _ in best]
        cues = torch.zeros(len(elements), 2)
        # without crossing passes the strip refiner places the crossings' rings as it places lines
        as_rectangles = self.cfg.crossing_passes > 0
        crossings = [i for i, e in enumerate(elements) if e.cls is MapClass.PED_CROSSING and as_rectangles]
        lines = [i for i, e in enumerate(elements) if not (e.cls is MapClass.PED_CROSSING and as_rectangles)]
        for picked, refiner, passes in (
            (crossings, self.crossing_refiner, self.cfg.crossing_passes),
            (lines, self.strip_refiner, self.cfg.strip_passes),
        ):
            if not picked or passes == 0:
                continue
            options = {"fill_unsure": self.cfg.fill_unsure} if refiner is self.strip_refiner else {}
            moved, their_cues = refiner.place([elements[i] for i in picked], *camera, tile, passes, **options)
            for i, m, c in zip(picked, moved, their_cues, strict=True):
                elements[i], cues[i] = m, c
        placed = [(e, s) for e, (_, s) in zip(elements, best, strict=True)]
        return placed + items[len(best) :], cues

    def remembered(self, items: ScoredMap, where: DrivePosition) -> ScoredMap:
        """One frame's map -> it with the drive's earlier maps carried in (the memory is reset
        when the drive changes; frames of a drive must come in capture order)."""
        if where.drive != self.drive:
            self.memory.reset()
            self.drive = where.drive
        own = FrameVectors(where.drive, [e for e, _ in items], np.array([s for _, s in items]))
        merged = self.memory.step(where.world_from_ego, own, where.frame)
        return list(zip(merged.elements, merged.scores.tolist(), strict=True))
