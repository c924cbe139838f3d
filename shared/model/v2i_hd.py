"""The V2I-HD network, assembled. ``build_model(cfg)`` is the one place that picks classes.

Data path (shapes for batch B, RSU cameras Nr):
    RSU:     images (B, Nr, 3, H, W) -> backbone -> view transform on the RSU grid (B, C, Hr, Wr)
             (+ ground detail of the same images, where configured)
             -> compressor -> message (B, C' + 1, Hr, Wr)            [encode_rsu: runs on the RSU]
    vehicle: front image (B, 3, H, W) -> backbone -> view transform on the ego grid (B, C, He, We)
             (+ ground detail, where configured)
             message -> decompressor -> warp into the ego grid -> uncertainty fusion
             -> BEV encoder -> map decoder -> class logits (B, N, K), points (B, N, Nv, 2)
                                                                         [forward: on the vehicle]
"""

from __future__ import annotations

import sys

import torch
from torch import Tensor, nn

from shared.geometry import BevGrid
from shared.map_elements import MapClass, MapElement
from shared.model.backbone import Backbone, feature_stride
from shared.model.bev_encoder import BevEncoder
from shared.model.bottleneck import Compressor, Decompressor
from shared.model.config import ModelConfig, Precision
from shared.model.crossing_refiner import FITTED_PREFIX as CROSSINGS_PREFIX
from shared.model.crossing_refiner import CrossingRefiner
from shared.model.decoder import MapDecoder
from shared.model.fusion import RsuWarp, UncertaintyFusion
from shared.model.gkt import GKTTransform
from shared.model.ground_detail import GroundDetail
from shared.model.ground_tile import TileView, batch_tiles, tile_grid
from shared.model.ipm import IPMTransform
from shared.model.lss import LSSTransform
from shared.model.placement_scorer import FITTED_PREFIX as PLACEMENT_PREFIX
from shared.model.placement_scorer import PlacementScorer
from shared.model.predict import line_scores, top_elements
from shared.model.refiner import FITTED_PREFIX as REFINER_PREFIX
from shared.model.refiner import StripRefiner
from shared.model.rescorer import FITTED_PREFIX as RESCORER_PREFIX
from shared.model.rescorer import Rescorer, num_features, pair_features

# the parts fitted after training, each to one trained network's outputs: a fine-tune or an
# average of the network drops them
FITTED_PREFIXES = (RESCORER_PREFIX, REFINER_PREFIX, CROSSINGS_PREFIX, PLACEMENT_PREFIX)


def build_view_transform(cfg: ModelConfig, grid: BevGrid, image_size: tuple[int, int]) -> nn.Module:
    vt, c = cfg.view_transform, cfg.backbone.channels
    stride = feature_stride(cfg.backbone.stages)
    if vt.kind == "gkt":
        return GKTTransform(c, grid, image_size, stride, kernel=vt.kernel, heads=vt.heads)
    if vt.kind == "ipm":
        return IPMTransform(c, grid, image_size, stride)
    return LSSTransform(c, grid, image_size, stride)


def build_ground_detail(cfg: ModelConfig, grid: BevGrid, image_size: tuple[int, int]) -> GroundDetail | None:
    gd = cfg.ground_detail
    if gd.width == 0:
        return None
    return GroundDetail(cfg.backbone.channels, grid, image_size, gd.width, gd.oversample)


# Precision -> the autocast dtype of the convolution stacks (None: no autocast)
PRECISIONS: dict[str, torch.dtype | None] = {"fp32": None, "bf16": torch.bfloat16}


class V2IHD(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.dense_dtype: torch.dtype | None = None  # set_precision
        c = cfg.backbone.channels
        self.backbone = Backbone(
            cfg.backbone.name, c, cfg.backbone.pretrained, cfg.backbone.stages
        )  # one CNN for both sides
        self.rsu_view = build_view_transform(cfg, cfg.rsu_bev.to_grid(), cfg.rsu_input_size)
        self.rsu_detail = build_ground_detail(cfg, cfg.rsu_bev.to_grid(), cfg.rsu_input_size)
        self.compressor = Compressor(c, cfg.bottleneck_channels)
        self.ego_view = build_view_transform(cfg, cfg.ego_bev.to_grid(), cfg.image_size)
        self.ego_detail = build_ground_detail(cfg, cfg.ego_bev.to_grid(), cfg.image_size)
        self.decompressor = Decompressor(cfg.bottleneck_channels, c)
        self.warp = RsuWarp(cfg.ego_bev.to_grid(), cfg.rsu_bev.to_grid())
        self.fusion = UncertaintyFusion(c)
        blocks = cfg.bev_encoder.blocks
        self.bev_encoder = BevEncoder(c, blocks) if blocks > 0 else nn.Identity()
        self.decoder = MapDecoder(cfg.decoder, c, extra_instances=cfg.loss.one_to_many.instances)
        # dense auxiliary supervision of the fused BEV (as MapTRv2): where each class's lines are
        self.seg_head = nn.Conv2d(c, 3, 1)
        # the same for the RSU's own BEV over its whole grid, read from the message (training only)
        self.rsu_line_head = nn.Conv2d(c, 3, 1) if cfg.rsu_line_head else None
        # learned pair scores, fitted after training (v2i rescore)
        rescored = cfg.rescorer
        features = num_features(c, rescored.network_features)
        self.rescorer = Rescorer(rescored.hidden, features) if rescored.hidden > 0 else None
        # element placement from the front image, fitted after training (v2i refine)
        r = cfg.refiner
        self.refiner = None
        if r.width > 0:
            placement = {"passes": r.passes, "fill_unsure": tuple(r.fill_unsure)}
            self.refiner = StripRefiner(r.width, r.points, r.reach_m, r.step_m, r.rsu_tile_m > 0, **placement)
        # crossings placed as rectangles from the same images, fitted after training (v2i refine-crossings)
        x = cfg.crossings
        self.crossings = (
            CrossingRefiner(x.width, x.points, x.reach_m, x.step_m, r.points, x.passes)
            if x.width > 0
            else None
        )
        # scores after placement, from how sure the refiners were, fitted after them (v2i rescore-placed)
        self.placement_scorer = PlacementScorer() if cfg.placement_scorer.fitted else None
        self.ego_grid = cfg.ego_bev.to_grid()  # where the vector maps are drawn

    def set_precision(self, precision: Precision) -> None:
        """Run the convolution stacks (backbone, ground-detail CNN, BEV encoder: most of the compute)
        in ``precision``, "fp32" or "bf16" (autocast; the weights stay fp32). Camera geometry, pixel
        sampling, fusion, the decoder's points and the losses always stay fp32: bf16 keeps 8 bits of
        mantissa, 0.2 m of a 60 m range.
        """
        if precision not in PRECISIONS:
            raise ValueError(f"precision: '{precision}', expected one of {sorted(PRECISIONS)}")
        on_cpu = next(self.parameters()).device.type == "cpu"
        if precision == "bf16" and on_cpu and not torch.ops.mkldnn._is_mkldnn_bf16_supported():
            # without AVX-512 bf16 / AMX, torch emulates bf16 convolutions many times slower than fp32
            capability = torch.backends.cpu.get_cpu_capability()
            print(
                f"warning: precision bf16 on a CPU without native bf16 ({capability}): it runs "
                "emulated, far slower than fp32 (--precision fp32)",
                file=sys.stderr,
            )
        self.dense_dtype = PRECISIONS[precision]

    def dense(self, module: nn.Module, x: Tensor, *more: Tensor) -> Tensor:
        """module(x, *more) in the precision set_precision chose, returned as fp32."""
        if self.dense_dtype is None:
            return module(x, *more)
        with torch.autocast(x.device.type, dtype=self.dense_dtype):
            return module(x, *more).float()

    def side_bev(
        self,
        transform: nn.Module,
        detail: GroundDetail | None,
        images: Tensor,
        intrinsics: Tensor,
        cam_from_grid: Tensor,
        cam_mask: Tensor,
    ) -> Tensor:
        """Cameras (B, N, 3, H, W) -> BEV (B, C, Hb, Wb) on one side's grid: the view transform of
        the backbone's features, plus the ground detail where the network has it."""
        bev = transform(self.features(images, cam_mask), intrinsics, cam_from_grid, cam_mask)
        if detail is not None:
            bev = bev + self.dense(detail, images, intrinsics, cam_from_grid, cam_mask)
        return bev

    def features(self, images: Tensor, cam_mask: Tensor) -> Tensor:
        """(B, N, 3, H, W), cam_mask (B, N) bool -> (B, N, C, H/s, W/s), s the backbone stride.

        Only the cameras that exist go through the backbone; padding cameras get zero features
        (every view transform masks them out anyway). An RSU is padded to max_rsu_cameras, and the
        synthetic ones have 1-4 cameras, so this spares a good part of the RSU's compute and keeps
        blank images out of the backbone's batch statistics in training.
        """
        mask = cam_mask.to(device=images.device, dtype=torch.bool)
        if bool(mask.all()) or not bool(mask.any()):
            return self.dense(self.backbone, images.flatten(0, 1)).unflatten(0, images.shape[:2])
        real = self.dense(self.backbone, images[mask])  # (M, C, H/s, W/s), M real cameras
        out = real.new_zeros((*images.shape[:2], *real.shape[1:]))
        out[mask] = real
        return out

    def encode_rsu(
        self, images: Tensor, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor
    ) -> Tensor:
        """The roadside half: RSU cameras -> message (B, C' + 1, Hr, Wr); the last channel is confidence."""
        bev = self.side_bev(self.rsu_view, self.rsu_detail, images, intrinsics, cam_from_grid, cam_mask)
        return self.compressor(bev)

    def decompress(self, features: Tensor, present: Tensor | None) -> Tensor:
        """Received features (B, C', Hr, Wr) -> (B, C, Hr, Wr). Only the items that really have a
        message go through: the all-zero stand-ins of a dropped link would otherwise enter the
        batch statistics in training (their cells are masked out of the fusion anyway)."""
        if present is None or bool(present.all()):
            return self.decompressor(features)
        keep = present.to(device=features.device, dtype=torch.bool)
        out = features.new_zeros((features.shape[0], self.cfg.backbone.channels, *features.shape[-2:]))
        if bool(keep.any()):
            out[keep] = self.decompressor(features[keep])
        return out

    def rsu_lines(self, message: Tensor) -> Tensor:
        """RSU message (B, C' + 1, Hr, Wr) -> per-class line logits (B, K, Hr, Wr) in the RSU grid
        (the auxiliary head; needs cfg.rsu_line_head)."""
        if self.rsu_line_head is None:
            raise ValueError("rsu_lines: this network has no RSU line head (model.rsu_line_head: false)")
        return self.rsu_line_head(self.decompressor(message[:, :-1]))

    def encode_ego(self, front: Tensor, front_intrinsics: Tensor, cam_from_ego: Tensor) -> Tensor:
        """The vehicle's own camera: front (B, 3, H, W), front_intrinsics (B, 3, 3), cam_from_ego
        (B, 4, 4) -> ego BEV (B, C, He, We). Needs no RSU message, so the vehicle can run it while
        the message is still on its way."""
        ones = front.new_ones(front.shape[0], 1, dtype=bool)
        return self.side_bev(
            self.ego_view,
            self.ego_detail,
            front[:, None],
            front_intrinsics[:, None],
            cam_from_ego[:, None],
            ones,
        )

    def decode_map(
        self,
        ego: Tensor,
        rsu_message: Tensor | None = None,
        grid_from_ego: Tensor | None = None,
        rsu_present: Tensor | None = None,
    ) -> list[dict[str, Tensor]]:
        """Ego BEV (B, C, He, We) + RSU message (B, C' + 1, Hr, Wr) or None (vehicle-only / link
        down), grid_from_ego (B, 4, 4), rsu_present (B,) bool: which batch items really have one.

        Returns one dict per decoder layer: pred_logits (B, N, K), pred_points (B, N, Nv, 2),
        instance_features (B, N, C); the last also carries bev_seg (B, K, He, We), the fused BEV's
        per-class line logits (auxiliary loss), and bev (B, C, He, We), the fused BEV itself.
        """
        if rsu_message is None:
            fused = self.fusion(ego, None, None, None)
        else:
            features, confidence = rsu_message[:, :-1], rsu_message[:, -1:]
            warped, valid = self.warp(self.decompress(features, rsu_present), grid_from_ego)
            conf, _ = self.warp(confidence, grid_from_ego)
            if rsu_present is not None:
                valid = valid * rsu_present.to(valid.dtype)[:, None, None, None]
            fused = self.fusion(ego, warped, conf, valid)
        fused = self.dense(self.bev_encoder, fused)
        outputs = self.decoder(fused)
        outputs[-1]["bev_seg"] = self.seg_head(fused)
        outputs[-1]["bev"] = fused  # what a rescorer with network_features samples along each element
        return outputs

    def forward(
        self,
        front: Tensor,
        front_intrinsics: Tensor,
        cam_from_ego: Tensor,
        rsu_message: Tensor | None = None,
        grid_from_ego: Tensor | None = None,
        rsu_present: Tensor | None = None,
    ) -> list[dict[str, Tensor]]:
        """The whole vehicle half: ``decode_map(encode_ego(...), ...)``."""
        ego = self.encode_ego(front, front_intrinsics, cam_from_ego)
        return self.decode_map(ego, rsu_message, grid_from_ego, rsu_present)

    def pair_scores(
        self, outputs: list[dict[str, Tensor]], rsu_present: Tensor, seg_power: float | None = None
    ) -> Tensor:
        """The decoder's per-layer outputs, rsu_present (B,) bool -> (B, N, K) score of each
        (instance, class) pair: the fitted rescorer's where the network has one and no
        ``seg_power`` is asked for; else the class probability times the BEV line evidence to
        ``seg_power`` (None: decoder.seg_rescore)."""
        power = self.cfg.decoder.seg_rescore
        if self.rescorer is not None and seg_power is None:
            network = self.cfg.rescorer.network_features
            features, _ = pair_features(outputs, self.ego_grid, rsu_present, power, network)
            return self.rescorer.scores(features)
        last = outputs[-1]
        power = power if seg_power is None else seg_power
        return line_scores(last["pred_logits"], last["pred_points"], last["bev_seg"], power)

    def scoring(self, seg_power: float | None = None) -> str:
        """How ``pair_scores`` scores with this ``seg_power``, as reports name it."""
        if self.rescorer is not None and seg_power is None:
            return "rescorer"
        return f"line evidence ** {self.cfg.decoder.seg_rescore if seg_power is None else seg_power}"

    def vector_maps(
        self, outputs: list[dict[str, Tensor]], rsu_present: Tensor, seg_power: float | None = None
    ) -> list[list[tuple[MapElement, float]]]:
        """The decoder's per-layer outputs -> per batch item the top-k (element, score) pairs, best
        first, in the ego frame (metres), scored by ``pair_scores``."""
        scores = self.pair_scores(outputs, rsu_present, seg_power)
        return top_elements(scores, outputs[-1]["pred_points"], self.ego_grid)

    def refined(
        self,
        maps: list[list[tuple[MapElement, float]]],
        front: Tensor,
        intrinsics: Tensor,
        cam_from_ego: Tensor,
        top_k: int | None = None,
        tiles: list[TileView | None] | None = None,
    ) -> list[list[tuple[MapElement, float]]]:
        """``vector_maps``' output and the batch's front cameras (front (B, 3, H, W), intrinsics
        (B, 3, 3), cam_from_ego (B, 4, 4), as ``front_inputs`` makes them) -> the same maps with
        each frame's best ``top_k`` elements (None: ``refiner.top_k``; 0: all) moved where the
        images place them (shared/model/refiner.py; the crossings as rectangles where a crossing
        refiner is fitted, shared/model/crossing_refiner.py), the rest kept; every element scored
        again from how sure its placement is where a placement scorer is fitted
        (shared/model/placement_scorer.py; ranked best first again), else the scores kept;
        unchanged for a network with neither refiner fitted. tiles: each frame's RSU ground tile,
        None where the link brought none (read by a strip refiner fitted with ``rsu_tile_m`` and
        by the crossing refiner fitted with it)."""
        if self.refiner is None and self.crossings is None:
            return maps
        tiles = [None] * len(maps) if tiles is None else tiles
        out = []
        for items, image, k, cam, tile in zip(maps, front, intrinsics, cam_from_ego, tiles, strict=True):
            frame, cues = self.placed_frame(items, (image, k, cam), tile, top_k)
            out.append(self.placement_scorer.rescored(frame, cues) if self.placement_scorer else frame)
        return out

    def placed_frame(
        self,
        items: list[tuple[MapElement, float]],
        camera: tuple[Tensor, Tensor, Tensor],
        tile: TileView | None,
        top_k: int | None = None,
    ) -> tuple[list[tuple[MapElement, float]], Tensor]:
        """One frame of ``refined``, before any placement scorer: its (element, score) pairs with the
        best ``top_k`` placed, and (placed, 2) how sure each placement is (``placement_cues``)."""
        top_k = self.cfg.refiner.top_k if top_k is None else top_k
        best = items[:top_k] if top_k > 0 else items  # vector_maps ranks best first
        moved, cues = self.placed([e for e, _ in best], camera, tile)
        return [(m, s) for m, (_, s) in zip(moved, best, strict=True)] + items[len(best) :], cues

    def placed(
        self, elements: list[MapElement], camera: tuple[Tensor, Tensor, Tensor], tile: TileView | None
    ) -> tuple[list[MapElement], Tensor]:
        """One frame's elements -> the same, each placed by the fitted part for it: crossings by the
        crossing refiner where there is one (it was fitted on the decoder's own rings), the rest by
        the strip refiner; and (E, 2) how sure each placement is (``placement_cues``; zero for an
        element no fitted part placed)."""
        cues = torch.zeros(len(elements), 2)
        if self.crossings is None:
            if self.refiner is None:
                return list(elements), cues
            return self.refiner.place(elements, *camera, tile)
        out, cues = self.crossings.place(elements, *camera, tile)
        others = [i for i, e in enumerate(elements) if e.cls is not MapClass.PED_CROSSING]
        if self.refiner is not None and others:
            moved, their_cues = self.refiner.place([elements[i] for i in others], *camera, tile)
            for i, m, c in zip(others, moved, their_cues, strict=True):
                out[i], cues[i] = m, c
        return out, cues

    def set_placement(
        self,
        top_k: int | None = None,
        passes: int | None = None,
        crossing_passes: int | None = None,
        fill_unsure: list[MapClass] | None = None,
    ) -> None:
        """Change how the fitted refiners place elements (none of it is a weight; None keeps a
        setting): the frame's best ``top_k`` (0: all), the strip refiner's and the crossing
        refiner's passes, and the classes whose unsure points follow their sure neighbours
        (``refiner.fill_unsure``). ``cfg`` records the result, as a checkpoint saved from it does."""
        least = {"top_k": (top_k, 0), "passes": (passes, 1), "crossing passes": (crossing_passes, 1)}
        for field, (value, lowest) in least.items():
            if value is not None and value < lowest:
                raise ValueError(f"refiner {field} must be >= {lowest}, got {value}")
        strip = {"top_k": top_k, "passes": passes, "fill_unsure": fill_unsure}
        r = self.cfg.refiner.model_copy(update={k: v for k, v in strip.items() if v is not None})
        edges = {} if crossing_passes is None else {"passes": crossing_passes}
        x = self.cfg.crossings.model_copy(update=edges)
        self.cfg = self.cfg.model_copy(update={"refiner": r, "crossings": x})
        if self.refiner is not None:
            self.refiner.passes, self.refiner.fill_unsure = r.passes, tuple(r.fill_unsure)
        if self.crossings is not None:
            self.crossings.passes = x.passes

    @property
    def reads_tiles(self) -> bool:
        """Whether the fitted refiner also reads the RSU's ground tile."""
        return self.refiner is not None and self.refiner.rsu_tile

    def tile_grid(self) -> BevGrid:
        """The cells of the ground tile this network's refiner reads (``refiner.rsu_tile_m``)."""
        return tile_grid(self.cfg.rsu_bev.to_grid(), self.cfg.refiner.rsu_tile_m)

    def ground_tiles(self, batch: dict) -> list[TileView | None] | None:
        """A collated batch -> each item's RSU ground tile, rendered here from its RSU cameras as
        the RSU renders it (shared/model/ground_tile.py); None if the refiner reads no tiles."""
        return batch_tiles(batch, self.tile_grid()) if self.reads_tiles else None


def build_model(cfg: ModelConfig) -> V2IHD:
    # channels-last weights make every convolution run channels-last (oneDNN on CPU, cuDNN on
    # GPU): the same numbers, and on the 2-core CPU 1.2-1.4x faster in fp32 and 1.3-1.5x in bf16
    # at batch 1 (bench_fps --memory-formats); state dicts load into it unchanged
    return V2IHD(cfg).to(memory_format=torch.channels_last)
