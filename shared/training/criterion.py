"""What training minimizes: the set losses of every decoder layer and the auxiliary dense ones.

The set criterion (Hungarian matching, focal, point L1 and direction losses) is
shared/model/losses.py; this adds the BEV line masks of the fused BEV and of the RSU's own grid,
and the RSU confidence's relevance mask, each weighted by ``LossConfig``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from shared.model.losses import SetCriterion
from shared.model.matcher import HungarianMatcher
from shared.training.config import LossConfig


def bev_seg_loss(logits: Tensor, targets: list[dict], pos_weight: float) -> Tensor:
    """Auxiliary BCE on the fused BEV's per-class line masks; logits (B, K, He, We)."""
    mask = torch.stack([t["bev_mask"] for t in targets])
    weight = torch.tensor(pos_weight, device=logits.device)
    return F.binary_cross_entropy_with_logits(logits, mask, pos_weight=weight)


def rsu_relevance_loss(out: dict, targets: list[dict]) -> Tensor:
    """BCE of the RSU confidence logits (Bp, Hr, Wr) against where the map elements are."""
    mask = torch.stack([targets[int(i)]["rsu_relevance"] for i in out["rsu_index"]])
    return F.binary_cross_entropy_with_logits(out["rsu_logit"], mask)


def rsu_lines_loss(out: dict, targets: list[dict], pos_weight: float) -> Tensor:
    """BCE of the RSU line head (Bp, K, Hr, Wr) against each class's lines in the RSU grid."""
    mask = torch.stack([targets[int(i)]["rsu_lines"] for i in out["rsu_index"]])
    weight = torch.tensor(pos_weight, device=mask.device)
    return F.binary_cross_entropy_with_logits(out["rsu_lines"], mask, pos_weight=weight)


def total_loss(
    loss: LossConfig,
    criterion: SetCriterion,
    outputs: list[dict],
    targets: list[dict],
    num_gt: float | None = None,
) -> dict:
    """Every decoder layer's set losses (``SetCriterion``, divided by ``num_gt``: by default the
    batch's GT count) plus the auxiliary dense ones that ``loss`` weighs above 0 and the outputs
    carry; ``loss`` is their sum."""
    last = outputs[-1]
    losses = criterion({**last, "aux_outputs": outputs[:-1]}, targets, num_gt)
    if loss.seg > 0:
        losses["loss_seg"] = loss.seg * bev_seg_loss(last["bev_seg"], targets, loss.seg_pos_weight)
        losses["loss"] = losses["loss"] + losses["loss_seg"]
    if loss.rsu_relevance > 0 and "rsu_logit" in last:
        losses["loss_rsu"] = loss.rsu_relevance * rsu_relevance_loss(last, targets)
        losses["loss"] = losses["loss"] + losses["loss_rsu"]
    if loss.rsu_lines > 0 and "rsu_lines" in last:
        losses["loss_rsu_lines"] = loss.rsu_lines * rsu_lines_loss(last, targets, loss.seg_pos_weight)
        losses["loss"] = losses["loss"] + losses["loss_rsu_lines"]
    return losses


def build_criterion(loss: LossConfig) -> SetCriterion:
    matcher = HungarianMatcher(cls_weight=loss.cls, pts_weight=loss.pts)
    return SetCriterion(
        num_classes=3, matcher=matcher, cls_weight=loss.cls, pts_weight=loss.pts, dir_weight=loss.dir
    )
