"""Learned pair scores: how likely each (instance, class) pair is a true positive.

The class head scores one pooled feature per instance and ranks the predictions poorly by where
they lie. This small MLP, fitted after training on the network's outputs for samples it was not
trained on (``v2i fit``, shared/training/fit_rescorer.py), reads cues the network already
computes and the class head cannot see together:
- the class probabilities of the last two decoder layers and how far the last layer still moved
  the points (a query that is still moving has not settled on a marking);
- the BEV line head's evidence along the element, and along it shifted 1 m each way (an element
  beside its line has more evidence to one side than on it);
- where the element lies and how long it is, and whether the RSU was heard;
- whether a higher-scoring pair of its class lies within 1 m (the greedy matching counts the
  second of two duplicates as a false positive);
- with ``network_features``, what the network itself holds about the instance: the last decoder
  layer's pooled instance feature (what its class head reads) and the fused BEV's features along
  the element (mean and max over its points and edge midpoints), 3 C more numbers.
Its output is the probability of a true positive at each evaluation threshold; the score is their
mean (``Rescorer.scores``, used by ``MapPipeline.pair_scores``). Shapes: batch B, instances N,
classes K, points Nv, features F.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from shared.geometry import BevGrid
from shared.metrics.chamfer_ap import DEFAULT_THRESHOLDS  # one output / grade per threshold
from shared.pipeline.scores import line_support, sample_along

SHIFT_M = 1.0  # how far the element is moved to compare the line evidence beside it
DUPLICATE_M = 1.0  # chamfer distance under which another pair of the class counts as a duplicate
NUM_FEATURES = 28  # the cues; network_features adds 3 C (C: the BEV / decoder channels)


def metric(points: Tensor, grid: BevGrid) -> Tensor:
    """(..., 2) normalized (x, y) -> metres in the ego frame (BevGrid.denormalize, in torch)."""
    span = points.new_tensor([grid.front + grid.rear, grid.left + grid.right])
    return points * span - points.new_tensor([grid.rear, grid.right])


def shifted_support(seg_logits: Tensor, points: Tensor, grid: BevGrid) -> Tensor:
    """(B, K, He, We), (B, N, Nv, 2) -> (B, N, K, 4): ``line_support`` with the element moved by
    SHIFT_M forward, back, left and right."""
    b, n = points.shape[:2]
    span = points.new_tensor([grid.front + grid.rear, grid.left + grid.right])
    moves = ((SHIFT_M, 0.0), (-SHIFT_M, 0.0), (0.0, SHIFT_M), (0.0, -SHIFT_M))
    moved = torch.cat([points + points.new_tensor(m) / span for m in moves], dim=1)  # (B, 4 N, Nv, 2)
    support = line_support(seg_logits, moved)  # (B, 4 N, K): one sampling for the four moves
    return support.view(b, len(moves), n, -1).permute(0, 2, 3, 1)


def pair_chamfer(points_m: Tensor) -> Tensor:
    """(B, N, Nv, 2) metres -> (B, N, N) symmetric chamfer distance between the instances' points."""
    b, n, nv, _ = points_m.shape
    flat = points_m.reshape(b, n * nv, 2)
    d = torch.cdist(flat, flat).view(b, n, nv, n, nv)
    one_way = d.min(-1).values.mean(2)  # (B, N, N): i's points to j's nearest
    return (one_way + one_way.transpose(1, 2)) / 2


def duplicate_cues(base: Tensor, chamfer: Tensor) -> Tensor:
    """base (B, N) one class's scores, chamfer (B, N, N) -> (B, N, 4): the best score of a
    higher-scoring duplicate (within DUPLICATE_M), how many there are, the distance to the nearest
    higher-scoring pair (capped at 10 m, / 10) and the pair's rank among the N over N (0: best)."""
    n = base.shape[1]
    other = ~torch.eye(n, dtype=torch.bool, device=base.device)[None]
    higher = (base[:, None, :] > base[:, :, None]) & other  # [b, i, j]: j scores above i
    dup = higher & (chamfer < DUPLICATE_M)
    best_dup = torch.where(dup, base[:, None, :].expand(-1, n, -1), torch.zeros_like(chamfer)).amax(-1)
    nearest = torch.where(higher, chamfer, torch.full_like(chamfer, 10.0)).amin(-1).clamp(max=10.0)
    return torch.stack([best_dup, dup.float().sum(-1), nearest / 10, higher.float().sum(-1) / n], -1)


def num_features(channels: int, network_features: bool) -> int:
    """How many features ``pair_features`` gives a network of ``channels`` BEV / decoder channels."""
    return NUM_FEATURES + (3 * channels if network_features else 0)


def along_element(bev: Tensor, points: Tensor) -> Tensor:
    """bev (B, C, He, We) fused BEV features, points (B, N, Nv, 2) normalized -> (B, N, 2 C): the
    features' mean and max over each element's points and edge midpoints. The closing edge's
    midpoint is included for every class (between an open line's two ends it lies off a curved
    line); the shipped rescorers were fitted so, unlike ``line_support``, which drops it for the open
    classes."""
    sampled = sample_along(bev, points)  # (B, C, N, 2 Nv)
    return torch.cat([sampled.mean(-1), sampled.amax(-1)], 1).transpose(1, 2)


def pair_parts(
    outputs: list[dict[str, Tensor]],
    grid: BevGrid,
    rsu_present: Tensor,
    seg_power: float,
    network_features: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:
    """``pair_features`` in two parts -> (instance part (B, N, S): what every class of an instance
    shares, class part (B, N, K, P), base scores (B, N, K)); S + P = num_features. The fit
    keeps them apart, so that its fit holds the instance part once per instance, not K times."""
    last, prev = outputs[-1], outputs[-2] if len(outputs) > 1 else outputs[-1]
    logits, points = last["pred_logits"].float(), last["pred_points"].float()
    seg = last["bev_seg"].float()
    b, n, k = logits.shape
    prob = logits.sigmoid()
    support = line_support(seg, points).clamp_min(1e-6)  # (B, N, K)
    base = prob * support**seg_power
    shifted = shifted_support(seg, points, grid)  # (B, N, K, 4)
    points_m = metric(points, grid)
    moved = (points_m - metric(prev["pred_points"].float(), grid)).norm(dim=-1).mean(-1, keepdim=True)
    length = (points_m[:, :, 1:] - points_m[:, :, :-1]).norm(dim=-1).sum(-1, keepdim=True) / 30
    extent = (points_m.amax(2) - points_m.amin(2)) / 30  # (B, N, 2)
    shared = [prob, support, moved, points.mean(2), length, extent]  # the same for every class
    if network_features:
        shared += [last["instance_features"].float(), along_element(last["bev"], points)]
    rsu = rsu_present.to(device=prob.device, dtype=prob.dtype)[:, None, None].expand(b, n, 1)
    chamfer = pair_chamfer(points_m)
    per_class = []
    for c in range(k):
        own = [
            logits[..., c : c + 1],
            prev["pred_logits"][..., c : c + 1].float().sigmoid(),
            base[..., c : c + 1],
            shifted[:, :, c],
            shifted[:, :, c].amax(-1, keepdim=True) - support[..., c : c + 1],
            duplicate_cues(base[..., c], chamfer),
            rsu,
            F.one_hot(torch.tensor(c, device=prob.device), k).to(prob.dtype).expand(b, n, k),
        ]
        per_class.append(torch.cat(own, -1))
    return torch.cat(shared, -1), torch.stack(per_class, 2), base


def pair_features(
    outputs: list[dict[str, Tensor]],
    grid: BevGrid,
    rsu_present: Tensor,
    seg_power: float,
    network_features: bool = False,
) -> tuple[Tensor, Tensor]:
    """The decoder's per-layer outputs (the last with bev_seg, and with network_features its
    instance_features and bev), rsu_present (B,) bool -> (features (B, N, K, num_features),
    base scores (B, N, K)): the base score is the class probability times the line evidence to
    ``seg_power``, as ``shared.pipeline.scores.line_scores`` scores. Each row is the instance's
    shared features, then the class's own (``pair_parts``)."""
    instance, per_class, base = pair_parts(outputs, grid, rsu_present, seg_power, network_features)
    k = per_class.shape[2]
    return torch.cat([instance[:, :, None].expand(-1, -1, k, -1), per_class], -1), base


class Rescorer(nn.Module):
    """features (..., F) -> logits (..., len(DEFAULT_THRESHOLDS)) of a true positive at each
    threshold. The features are standardized with the statistics of the samples it was fitted on."""

    def __init__(self, hidden: int, features: int = NUM_FEATURES) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(features))
        self.register_buffer("std", torch.ones(features))
        self.mlp = nn.Sequential(
            nn.Linear(features, hidden),
            nn.GELU(),
            nn.Linear(hidden, hidden),
            nn.GELU(),
            nn.Linear(hidden, len(DEFAULT_THRESHOLDS)),
        )

    def forward(self, features: Tensor) -> Tensor:
        return self.mlp((features - self.mean) / self.std)

    def scores(self, features: Tensor) -> Tensor:
        """(..., F) -> (...,): the mean true-positive probability over the thresholds."""
        return self(features).sigmoid().mean(-1)
