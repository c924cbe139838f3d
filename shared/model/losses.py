"""Set criterion for vectorized map decoding (MapTR-style, DETR layout).

For each decoder layer the predictions are matched to the GT with ``HungarianMatcher``,
then three losses are computed and each multiplied by its weight:

* ``loss_cls``: sigmoid focal loss over all (query, class) logits; a matched query's
  target is the one-hot of its GT label, an unmatched query's target is all zeros.
  Summed and divided by ``num_gt`` (as Deformable-DETR).
* ``loss_pts``: L1 between each matched query's points and its GT's points in the
  ordering the matcher picked, summed over the Nv points and 2 coordinates and divided
  by ``num_gt`` (MapTR's PtsL1Loss with avg_factor = number of positives). It is thus
  the mean, over GT instances, of the per-instance summed L1 (Nv * 2 terms).
* ``loss_dir``: minus the cosine similarity between the predicted edge vectors
  ``pts[j+1] - pts[j]`` and the GT's edges in the same ordering (closed polygons also
  include the closing edge ``pts[0] - pts[Nv-1]``), summed over edges and divided by
  ``num_gt`` as MapTR's PtsDirCosLoss. MapTR uses ``1 - cos``; ``-cos`` differs by the
  constant (number of edges / num_gt), so gradients are identical, and a perfect
  prediction gives ``-dir_weight * n_edges / num_gt`` (``-(Nv - 1)`` per open
  polyline and ``-Nv`` per closed polygon, times ``dir_weight``, averaged over GT).
  Cosines are taken in the normalized [0, 1] frame the points live in.

``num_gt`` is the number of GT elements in the batch (averaged over processes when
torch.distributed is initialized), clamped to at least 1 so empty batches are finite.

outputs: {"pred_logits": (B, N, K), "pred_points": (B, N, Nv, 2),
          "aux_outputs": [ {"pred_logits", "pred_points"} per intermediate layer ]}
targets: B dicts {"labels": (G,) long, "points": (G, Nv, 2) in [0, 1], "closed": (G,) bool}
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.ops import sigmoid_focal_loss

from shared.model.matcher import HungarianMatcher, MatchIndices, gt_permutations


def num_gt_instances(targets: list[dict], device: torch.device) -> float:
    """Number of GT elements in the batch, averaged across processes, clamped to >= 1."""
    num = torch.tensor(float(sum(len(t["labels"]) for t in targets)), device=device)
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.all_reduce(num)
        num = num / torch.distributed.get_world_size()
    return max(float(num.item()), 1.0)


def edge_vectors(points: Tensor, closed: Tensor) -> tuple[Tensor, Tensor]:
    """points (M, Nv, 2), closed (M,) -> edges (M, Nv, 2) and mask (M, Nv) bool.

    edges[:, j] = points[:, j+1] - points[:, j] for j < Nv - 1 and the closing edge
    points[:, 0] - points[:, Nv-1] at j = Nv - 1, which is masked out for open polylines.
    """
    edges = torch.roll(points, shifts=-1, dims=1) - points
    mask = torch.ones(edges.shape[:2], dtype=torch.bool, device=points.device)
    mask[:, -1] = closed.to(device=points.device, dtype=torch.bool)
    return edges, mask


class SetCriterion(nn.Module):
    """Matching + weighted focal / point L1 / edge-direction losses for every decoder layer."""

    def __init__(
        self,
        num_classes: int = 3,
        matcher: HungarianMatcher | None = None,
        cls_weight: float = 2.0,
        pts_weight: float = 5.0,
        dir_weight: float = 0.005,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
    ) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.matcher = matcher if matcher is not None else HungarianMatcher()
        self.cls_weight = cls_weight
        self.pts_weight = pts_weight
        self.dir_weight = dir_weight
        self.focal_alpha = focal_alpha
        self.focal_gamma = focal_gamma

    def loss_cls(
        self, logits: Tensor, targets: list[dict], indices: list[MatchIndices], num_gt: float
    ) -> Tensor:
        """logits (B, N, K) -> scalar focal loss (unweighted)."""
        target = torch.zeros_like(logits)  # (B, N, K)
        for b, (idx_pred, idx_gt, _) in enumerate(indices):
            labels = targets[b]["labels"].to(logits.device)[idx_gt.to(logits.device)]
            target[b, idx_pred.to(logits.device), labels] = 1.0
        loss = sigmoid_focal_loss(logits, target, self.focal_alpha, self.focal_gamma, reduction="sum")
        return loss / num_gt

    def matched_points(
        self, points: Tensor, targets: list[dict], indices: list[MatchIndices]
    ) -> tuple[Tensor, Tensor, Tensor] | None:
        """points (B, N, Nv, 2) -> every match's (points (M_total, Nv, 2), its GT's points in the
        matcher's ordering (M_total, Nv, 2), closed (M_total,)) in ``indices`` order; None
        without any match."""
        device = points.device
        src, tgt, closed = [], [], []
        for b, (idx_pred, idx_gt, perm) in enumerate(indices):
            if len(idx_pred) == 0:
                continue
            idx_gt = idx_gt.to(device)
            gt_closed = targets[b]["closed"].to(device)[idx_gt]  # (M,)
            perms, _ = gt_permutations(targets[b]["points"].to(device)[idx_gt], gt_closed)  # (M, P, Nv, 2)
            tgt.append(perms[torch.arange(len(idx_gt), device=device), perm.to(device)])  # (M, Nv, 2)
            src.append(points[b, idx_pred.to(device)])  # (M, Nv, 2)
            closed.append(gt_closed)
        if not src:
            return None
        src_pts = torch.cat(src)  # (M_total, Nv, 2)
        return src_pts, torch.cat(tgt).to(src_pts.dtype), torch.cat(closed)

    def loss_geometry(self, matched: tuple[Tensor, Tensor, Tensor], num_gt: float) -> tuple[Tensor, Tensor]:
        """matched_points' output -> (point L1, edge direction) scalar losses (unweighted)."""
        src_pts, tgt_pts, closed = matched
        loss_pts = F.l1_loss(src_pts, tgt_pts, reduction="sum") / num_gt

        src_edges, mask = edge_vectors(src_pts, closed)  # (M_total, Nv, 2), (M_total, Nv)
        tgt_edges, _ = edge_vectors(tgt_pts, closed)
        cos = F.cosine_similarity(src_edges, tgt_edges, dim=-1, eps=1e-8)  # (M_total, Nv)
        loss_dir = -(cos * mask).sum() / num_gt
        return loss_pts, loss_dir

    def layer_losses(
        self, logits: Tensor, points: Tensor, targets: list[dict], num_gt: float
    ) -> dict[str, Tensor]:
        """One decoder layer -> {"loss_cls", "loss_pts", "loss_dir"}, each already weighted."""
        if logits.shape[-1] != self.num_classes:
            raise ValueError(f"pred_logits has {logits.shape[-1]} classes, expected {self.num_classes}")
        indices = self.matcher(logits, points, targets)
        matched = self.matched_points(points, targets, indices)
        if matched is None:  # no GT anywhere: zero losses that still belong to the graph
            loss_pts = loss_dir = points.sum() * 0.0
        else:
            loss_pts, loss_dir = self.loss_geometry(matched, num_gt)
        return {
            "loss_cls": self.cls_weight * self.loss_cls(logits, targets, indices, num_gt),
            "loss_pts": self.pts_weight * loss_pts,
            "loss_dir": self.dir_weight * loss_dir,
        }

    def forward(self, outputs: dict, targets: list[dict], num_gt: float | None = None) -> dict[str, Tensor]:
        """Weighted losses of the last layer, of aux layer i (suffix ``_{i}``) and their sum ``loss``;
        num_gt: what the sums are divided by (None: ``num_gt_instances`` of ``targets``)."""
        if num_gt is None:
            num_gt = num_gt_instances(targets, outputs["pred_logits"].device)
        losses = self.layer_losses(outputs["pred_logits"], outputs["pred_points"], targets, num_gt)
        for i, aux in enumerate(outputs.get("aux_outputs", [])):
            aux_losses = self.layer_losses(aux["pred_logits"], aux["pred_points"], targets, num_gt)
            losses.update({f"{k}_{i}": v for k, v in aux_losses.items()})
        losses["loss"] = torch.stack(list(losses.values())).sum()
        return losses
