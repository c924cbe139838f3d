"""Hungarian matcher between predicted and ground-truth map elements (MapTR-style).

The cost of assigning query ``i`` to GT element ``j`` is

    C[i, j] = cls_weight * focal_cost(logits_i, label_j) + pts_weight * min_p L1(points_i, gamma_p(gt_j))

where ``focal_cost`` is the sigmoid focal form of Deformable-DETR and the point cost is
the mean absolute difference (over the Nv points and 2 coordinates) against the best of
the GT's equivalent orderings ``gamma_p`` (2 for an open polyline, 2 * Nv for a closed
polygon; see ``shared.map_elements.permutation_indices``). The assignment minimizing
the total cost is found per batch item with ``scipy.optimize.linear_sum_assignment``.

Targets (one dict per batch item, G elements, points normalized to [0, 1]):
    labels: LongTensor (G,); points: FloatTensor (G, Nv, 2); closed: BoolTensor (G,)
"""

from __future__ import annotations

from functools import lru_cache

import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from shared.map_elements import permutation_indices

MatchIndices = tuple[Tensor, Tensor, Tensor]


@lru_cache(maxsize=64)
def _index_table(nv: int, closed: bool, p_max: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """(P_max, Nv) long gather indices and (P_max,) bool validity of one group.

    Rows past the group size P (2 or 2 * Nv) repeat the identity ordering so that the
    padded points are finite and harmless; they are flagged invalid all the same.
    """
    idx = torch.as_tensor(permutation_indices(nv, closed), dtype=torch.long)  # (P, Nv)
    p = idx.shape[0]
    table = idx[:1].repeat(p_max, 1)  # (P_max, Nv), identity everywhere
    table[:p] = idx
    valid = torch.arange(p_max) < p  # (P_max,)
    return table.to(device), valid.to(device)


def gt_permutations(points: Tensor, closed: Tensor) -> tuple[Tensor, Tensor]:
    """All equivalent orderings of each GT element, padded to a common group size.

    points: (G, Nv, 2); closed: (G,) bool.
    Returns padded (G, P_max, Nv, 2) and valid (G, P_max) bool, where P_max = 2 * Nv if
    any element is closed else 2. Row ``p`` of element ``g`` is ``points[g][perm_p]`` with
    ``perm_p`` the p-th row of ``permutation_indices(Nv, closed[g])``; rows with
    ``valid == False`` are padding (a copy of the identity ordering).
    """
    g, nv, d = points.shape
    closed = closed.to(device=points.device, dtype=torch.bool)
    has_closed = bool(closed.any())
    p_max = 2 * nv if has_closed else 2
    table, valid = _index_table(nv, False, p_max, points.device)  # (P_max, Nv), (P_max,)
    table, valid = table.expand(g, p_max, nv), valid.expand(g, p_max)
    if has_closed:
        closed_idx, closed_valid = _index_table(nv, True, p_max, points.device)
        is_closed = closed[:, None]  # (G, 1)
        table = torch.where(is_closed[..., None], closed_idx, table)  # (G, P_max, Nv)
        valid = torch.where(is_closed, closed_valid, valid)  # (G, P_max)
    src = points[:, None].expand(g, p_max, nv, d)  # (G, P_max, Nv, 2)
    padded = torch.gather(src, 2, table[..., None].expand(g, p_max, nv, d))
    return padded, valid.clone()  # clone: never hand out a view of the cached table


def focal_class_cost(logits: Tensor, labels: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Deformable-DETR sigmoid focal classification cost.

    logits: (N, K) raw scores; labels: (G,) class indices. Returns (N, G): the focal loss
    of calling query i class labels[j] minus that of calling it background for that class.
    """
    prob = logits.float().sigmoid()  # (N, K)
    eps = 1e-8
    neg = (1 - alpha) * prob.pow(gamma) * -(1 - prob + eps).log()
    pos = alpha * (1 - prob).pow(gamma) * -(prob + eps).log()
    return pos[:, labels] - neg[:, labels]


def point_cost(pred_points: Tensor, gt_points: Tensor, closed: Tensor) -> tuple[Tensor, Tensor]:
    """Permutation-invariant mean L1 point cost.

    pred_points: (N, Nv, 2); gt_points: (G, Nv, 2); closed: (G,).
    Returns cost (N, G), the mean |pred - gamma_p(gt)| over points and coordinates for the
    best ordering, and perm (N, G) long, the index p of that ordering.
    """
    n, nv, d = pred_points.shape
    g = gt_points.shape[0]
    perms, valid = gt_permutations(gt_points.float(), closed)  # (G, P, Nv, 2), (G, P)
    p = perms.shape[1]
    dist = torch.cdist(pred_points.float().reshape(n, nv * d), perms.reshape(g * p, nv * d), p=1)
    dist = dist.view(n, g, p) / (nv * d)  # (N, G, P) mean L1
    dist = dist.masked_fill(~valid[None], float("inf"))
    return dist.min(dim=-1)  # values (N, G), indices (N, G)


class HungarianMatcher:
    """One-to-one assignment of queries to GT map elements (cost described in the module doc)."""

    def __init__(
        self,
        cls_weight: float = 2.0,
        pts_weight: float = 5.0,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
    ) -> None:
        self.cls_weight = cls_weight
        self.pts_weight = pts_weight
        self.focal_alpha = focal_alpha
        self.focal_gamma = focal_gamma

    def cost_matrix(self, logits: Tensor, points: Tensor, target: dict) -> tuple[Tensor, Tensor]:
        """One batch item. logits (N, K), points (N, Nv, 2) -> cost (N, G), best perm (N, G)."""
        labels = target["labels"].to(logits.device)
        cost_cls = focal_class_cost(logits, labels, self.focal_alpha, self.focal_gamma)  # (N, G)
        cost_pts, perm = point_cost(points, target["points"].to(points.device), target["closed"])
        return self.cls_weight * cost_cls + self.pts_weight * cost_pts, perm

    @torch.no_grad()
    def __call__(self, pred_logits: Tensor, pred_points: Tensor, targets: list[dict]) -> list[MatchIndices]:
        """pred_logits (B, N, K), pred_points (B, N, Nv, 2), targets: B dicts.

        Returns, per batch item, (idx_pred (M,), idx_gt (M,), perm (M,)) int64 CPU tensors
        with M = min(N, G): query idx_pred[m] is matched to GT element idx_gt[m], whose
        ``perm[m]``-th ordering (row of ``gt_permutations``) is the closest to it.
        """
        out: list[MatchIndices] = []
        for b, target in enumerate(targets):
            if len(target["labels"]) == 0:
                empty = torch.zeros(0, dtype=torch.long)
                out.append((empty, empty.clone(), empty.clone()))
                continue
            cost, perm = self.cost_matrix(pred_logits[b], pred_points[b], target)
            cost = cost.cpu()
            if not torch.isfinite(cost).all():  # e.g. NaN predictions: keep the solver well defined
                cost = torch.nan_to_num(cost, nan=1e6, posinf=1e6, neginf=-1e6)
            rows, cols = linear_sum_assignment(cost.numpy())
            idx_pred = torch.as_tensor(rows, dtype=torch.long)
            idx_gt = torch.as_tensor(cols, dtype=torch.long)
            out.append((idx_pred, idx_gt, perm.cpu()[idx_pred, idx_gt]))
        return out
