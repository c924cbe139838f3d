"""The V2I-HD network, assembled. ``build_network(cfg)`` is the one place that picks classes.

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
from shared.model.backbone import Backbone, feature_stride
from shared.model.bev_encoder import BevEncoder
from shared.model.bottleneck import Compressor, Decompressor
from shared.model.config import NetworkConfig, Precision
from shared.model.decoder import MapDecoder
from shared.model.fusion import RsuWarp, UncertaintyFusion
from shared.model.gkt import GKTTransform
from shared.model.ground_detail import GroundDetail
from shared.model.ipm import IPMTransform
from shared.model.lss import LSSTransform


def build_view_transform(cfg: NetworkConfig, grid: BevGrid, image_size: tuple[int, int]) -> nn.Module:
    vt, c = cfg.view_transform, cfg.backbone.channels
    stride = feature_stride(cfg.backbone.stages)
    if vt.kind == "gkt":
        return GKTTransform(c, grid, image_size, stride, kernel=vt.kernel, heads=vt.heads)
    if vt.kind == "ipm":
        return IPMTransform(c, grid, image_size, stride)
    return LSSTransform(c, grid, image_size, stride)


def build_ground_detail(
    cfg: NetworkConfig, grid: BevGrid, image_size: tuple[int, int]
) -> GroundDetail | None:
    gd = cfg.ground_detail
    if gd.width == 0:
        return None
    return GroundDetail(cfg.backbone.channels, grid, image_size, gd.width, gd.oversample)


# RSU cells on each side of a cell that the decompressor's output there reads (two 3 x 3 convolutions)
DECOMPRESSOR_REACH = 2
# Precision -> the autocast dtype of the convolution stacks (None: no autocast)
PRECISIONS: dict[str, torch.dtype | None] = {"fp32": None, "bf16": torch.bfloat16}


class V2IHD(nn.Module):
    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.dense_dtype: torch.dtype | None = None  # set_precision
        # for an exported graph (shared/onnx): no shape that depends on the data (every camera
        # slot through the backbone, the whole RSU grid decompressed), the same outputs
        self.static_shapes = False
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
        self.decoder = MapDecoder(cfg.decoder, c)
        # dense auxiliary supervision of the fused BEV (as MapTRv2): where each class's lines are
        self.seg_head = nn.Conv2d(c, 3, 1)
        # the same for the RSU's own BEV over its whole grid, read from the message (training only)
        self.rsu_line_head = nn.Conv2d(c, 3, 1) if cfg.rsu_line_head else None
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
        if self.static_shapes or bool(mask.all()) or not bool(mask.any()):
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
            # only the RSU cells the ego grid reads are decompressed: the rest of the grid would
            # be computed and never looked at
            if self.static_shapes:
                window, decoded = None, self.decompressor(features)
            else:
                rows, cols = window = self.warp.window(grid_from_ego, DECOMPRESSOR_REACH)
                decoded = self.decompress(features[..., rows, cols], rsu_present)
            warped, valid = self.warp(decoded, grid_from_ego, window)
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


def build_network(cfg: NetworkConfig) -> V2IHD:
    # channels-last weights make every convolution run channels-last (oneDNN on CPU, cuDNN on
    # GPU): the same numbers, and on the 2-core CPU 1.2-1.4x faster in fp32 and 1.3-1.5x in bf16
    # at batch 1 (bench_fps --memory-formats); state dicts load into it unchanged
    return V2IHD(cfg).to(memory_format=torch.channels_last)
