"""Network outputs -> vector maps: the top-k (instance, class) pairs as metric ego-frame elements."""

from __future__ import annotations

import torch
from torch import Tensor

from shared.geometry import BevGrid
from shared.map_elements import CLASSES, MapElement

TOP_K = 50  # MapTR keeps the 50 best query x class pairs, with no score threshold


def decode_predictions(
    logits: Tensor, points: Tensor, grid: BevGrid, top_k: int = TOP_K
) -> list[list[tuple[MapElement, float]]]:
    """logits (B, N, K), points (B, N, Nv, 2) normalized -> per batch item [(element, score), ...],
    best first, in the ego frame (metres)."""
    b, n, k = logits.shape
    scores = logits.detach().sigmoid().flatten(1).float()  # (B, N*K)
    best, flat = scores.topk(min(top_k, n * k), dim=1)
    out = []
    for i in range(b):
        instance = torch.div(flat[i], k, rounding_mode="floor")
        metric = grid.denormalize(points[i, instance].detach().float().cpu().numpy())  # (top_k, Nv, 2)
        out.append(
            [
                (MapElement(CLASSES[int(c)], pts), float(s))
                for c, pts, s in zip((flat[i] % k).tolist(), metric, best[i].tolist(), strict=True)
            ]
        )
    return out
