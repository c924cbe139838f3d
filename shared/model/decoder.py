"""The map decoder: hierarchical queries, self-attention, deformable cross-attention to the BEV,
and layer-by-layer reference-point refinement (MapTR-style, with the paper's decoupled attention).

Points live in normalized BEV coordinates (BevGrid.normalize): x in [0, 1] from the rear edge
to the front edge, y in [0, 1] from the right edge to the left edge.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from shared.model.attention import build_self_attention
from shared.model.config import DecoderConfig


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    x = x.clamp(eps, 1 - eps)
    return torch.log(x / (1 - x))


def to_grid_sample(points: Tensor) -> Tensor:
    """Normalized BEV points (..., 2) -> grid_sample (u, v): u runs along columns (left = y max),
    v along rows (front = x max)."""
    return torch.stack([(1 - points[..., 1]) * 2 - 1, (1 - points[..., 0]) * 2 - 1], dim=-1)


class BevDeformableAttention(nn.Module):
    """Each query samples P points per head around its reference point in the BEV and mixes them."""

    def __init__(self, dim: int, heads: int, points: int) -> None:
        super().__init__()
        self.heads, self.points = heads, points
        self.offsets = nn.Linear(dim, heads * points * 2)
        self.weights = nn.Linear(dim, heads * points)
        self.value = nn.Conv2d(dim, dim, 1)
        self.out = nn.Linear(dim, dim)
        nn.init.zeros_(self.offsets.weight)
        # start with points spread on a small ring around the reference, like Deformable DETR
        angles = torch.arange(heads * points, dtype=torch.float32) * (2 * torch.pi / (heads * points))
        ring = torch.stack([angles.cos(), angles.sin()], -1) * 0.02
        self.offsets.bias.data.copy_(ring.flatten())

    def forward(self, query: Tensor, reference: Tensor, bev: Tensor) -> Tensor:
        """query (B, Q, C), reference (B, Q, 2) normalized, bev (B, C, H, W) -> (B, Q, C)."""
        b, q, c = query.shape
        h, p = self.heads, self.points
        value = self.value(bev).reshape(b * h, c // h, *bev.shape[-2:])
        loc = reference[:, :, None] + self.offsets(query).view(b, q, h * p, 2)  # (B, Q, h*P, 2)
        grid = to_grid_sample(loc).view(b, q, h, p, 2).permute(0, 2, 1, 3, 4).reshape(b * h, q, p, 2)
        sampled = F.grid_sample(value, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        weights = self.weights(query).view(b, q, h, p).softmax(-1).permute(0, 2, 1, 3).reshape(b * h, 1, q, p)
        mixed = (sampled * weights).sum(-1).view(b, c, q)  # (B, C, Q)
        return self.out(mixed.transpose(1, 2))


class DecoderLayer(nn.Module):
    def __init__(self, cfg: DecoderConfig, dim: int) -> None:
        super().__init__()
        self.self_attn = build_self_attention(cfg.self_attn, dim, cfg.heads, cfg.dropout)
        self.cross_attn = BevDeformableAttention(dim, cfg.heads, cfg.sampling_points)
        self.ffn = nn.Sequential(
            nn.Linear(dim, cfg.ffn), nn.ReLU(True), nn.Dropout(cfg.dropout), nn.Linear(cfg.ffn, dim)
        )
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(3))
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, pos: Tensor, reference: Tensor, bev: Tensor) -> Tensor:
        """x, pos (B, N, Nv, C); reference (B, N, Nv, 2); bev (B, C, H, W) -> (B, N, Nv, C)."""
        b, n, nv, c = x.shape
        x = self.norms[0](x + self.drop(self.self_attn(x, pos)))
        flat = (x + pos).view(b, n * nv, c)
        x = self.norms[1](x + self.drop(self.cross_attn(flat, reference.view(b, n * nv, 2), bev).view_as(x)))
        return self.norms[2](x + self.drop(self.ffn(x)))


class MapDecoder(nn.Module):
    """BEV (B, C, H, W) -> per layer: class logits (B, N, K), points (B, N, Nv, 2) in [0, 1] and
    the pooled instance features (B, N, C) the class head read (a fitted rescorer reads them too).
    """

    def __init__(self, cfg: DecoderConfig, dim: int, num_classes: int = 3) -> None:
        super().__init__()
        self.cfg = cfg
        self.instance_embed = nn.Embedding(cfg.instances, 2 * dim)
        self.point_embed = nn.Embedding(cfg.points, 2 * dim)
        self.reference = nn.Linear(dim, 2)
        self.layers = nn.ModuleList(DecoderLayer(cfg, dim) for _ in range(cfg.layers))
        self.cls_heads = nn.ModuleList(nn.Linear(dim, num_classes) for _ in range(cfg.layers))
        self.reg_heads = nn.ModuleList(
            nn.Sequential(nn.Linear(dim, dim), nn.ReLU(True), nn.Linear(dim, 2)) for _ in range(cfg.layers)
        )
        bias = -torch.log(torch.tensor((1 - 0.01) / 0.01))  # focal-loss prior: p = 0.01
        for head in self.cls_heads:
            nn.init.constant_(head.bias, float(bias))
        for head in self.reg_heads:
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)

    def forward(self, bev: Tensor) -> list[dict[str, Tensor]]:
        return self.decode(self.instance_embed.weight, bev)

    def decode(self, instances: Tensor, bev: Tensor) -> list[dict[str, Tensor]]:
        """instances (N, 2C) query embeddings, bev (B, C, H, W) -> one dict per layer."""
        b = bev.shape[0]
        # hierarchical queries: instance embedding + point embedding -> (N, Nv, 2C)
        embed = instances[:, None] + self.point_embed.weight[None]
        pos, x = embed.unsqueeze(0).expand(b, -1, -1, -1).chunk(2, dim=-1)
        reference = self.reference(pos).sigmoid()  # (B, N, Nv, 2)
        outputs = []
        for layer, cls_head, reg_head in zip(self.layers, self.cls_heads, self.reg_heads, strict=True):
            x = layer(x, pos, reference, bev)
            points = (inverse_sigmoid(reference) + reg_head(x)).sigmoid()
            pooled = x.mean(dim=2)  # (B, N, C): what the class head reads of each instance
            outputs.append(
                {"pred_logits": cls_head(pooled), "pred_points": points, "instance_features": pooled}
            )
            reference = points.detach()  # each layer refines the last one's points
        return outputs
