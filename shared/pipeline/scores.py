"""Network outputs -> vector maps: the top-k (instance, class) pairs as metric ego-frame elements.

A pair's score is its class probability, optionally times the BEV evidence for it: the mean
probability that the network's own BEV line head (``bev_seg``) gives the class along the
element, to a power (the profile's ``line_power``). The decoder's class head sees one pooled feature
per instance and knows little about where exactly its points lie; the line head sees every cell,
so an element drawn off its line loses rank against one drawn on it. A network with a fitted
rescorer scores its pairs with that instead (shared/pipeline/rescorer.py, ``MapPipeline.pair_scores``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from shared.geometry import BevGrid
from shared.map_elements import CLASSES, MapElement
from shared.model.decoder import to_grid_sample

TOP_K = 50  # MapTR keeps the 50 best query x class pairs, with no score threshold


def sample_along(bev: Tensor, points: Tensor) -> Tensor:
    """bev (B, C, He, We) maps on the ego grid (row 0 at the front, column 0 at the left), points
    (B, N, Nv, 2) normalized (x, y) -> (B, C, N, 2 Nv): the maps at each element's points, then at
    the midpoints of its edges (the last one the closing edge, a polygon's)."""
    mid = (points + points.roll(-1, dims=2)) / 2  # (B, N, Nv, 2); the last closes the ring
    along = torch.cat([points, mid], dim=2)  # (B, N, 2 Nv, 2)
    return F.grid_sample(bev.float(), to_grid_sample(along.float()), align_corners=False)


def line_support(seg_logits: Tensor, points: Tensor) -> Tensor:
    """seg_logits (B, K, He, We) BEV line logits, points (B, N, Nv, 2) normalized (x, y) ->
    (B, N, K): each class's mean line probability along each element, sampled at its points and
    the midpoints of its edges (a polygon's closing edge for the closed classes only)."""
    prob = sample_along(seg_logits.float().sigmoid(), points)  # (B, K, N, 2 Nv)
    weight = torch.ones(len(CLASSES), prob.shape[-1], device=prob.device)
    weight[[not c.closed for c in CLASSES], -1] = 0.0  # an open line has no closing edge
    support = (prob * weight[None, :, None]).sum(-1) / weight.sum(-1)[None, :, None]  # (B, K, N)
    return support.transpose(1, 2)


def line_scores(
    logits: Tensor, points: Tensor, seg_logits: Tensor | None = None, seg_power: float = 0.0
) -> Tensor:
    """logits (B, N, K), points (B, N, Nv, 2) -> (B, N, K) pair scores: the class probability,
    times ``line_support`` ** seg_power where seg_logits (B, K, He, We) are given and seg_power > 0."""
    scores = logits.detach().float().sigmoid()
    if seg_logits is not None and seg_power > 0:
        scores = scores * line_support(seg_logits.detach(), points.detach()).clamp_min(1e-6) ** seg_power
    return scores


def top_elements(
    scores: Tensor, points: Tensor, grid: BevGrid, top_k: int = TOP_K
) -> list[list[tuple[MapElement, float]]]:
    """scores (B, N, K) per (instance, class) pair, points (B, N, Nv, 2) normalized -> per batch
    item the top_k pairs [(element, score), ...], best first, in the ego frame (metres)."""
    b, n, k = scores.shape
    best, flat = scores.detach().float().flatten(1).topk(min(top_k, n * k), dim=1)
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
