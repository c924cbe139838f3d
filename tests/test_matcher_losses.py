"""Tests for shared.model.matcher (Hungarian matching) and shared.model.losses (SetCriterion)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from shared.map_elements import CLASSES, MapClass, permutations
from shared.model.losses import SetCriterion, edge_vectors
from shared.model.matcher import HungarianMatcher, gt_permutations, point_cost

NV = 6
LABELS = [MapClass.PED_CROSSING.index, MapClass.DIVIDER.index, MapClass.STOP_LINE.index]


def make_target(labels: list[int], seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    return {
        "labels": torch.tensor(labels, dtype=torch.long),
        "points": torch.rand(len(labels), NV, 2, generator=gen),
        "closed": torch.tensor([CLASSES[c].closed for c in labels], dtype=torch.bool),
    }


def empty_target() -> dict:
    return {
        "labels": torch.zeros(0, dtype=torch.long),
        "points": torch.zeros(0, NV, 2),
        "closed": torch.zeros(0, dtype=torch.bool),
    }


def perfect_outputs(target: dict, query_of_gt: list[int], n_queries: int = 5, seed: int = 1) -> dict:
    """Queries query_of_gt[g] predict GT g exactly with a confident correct class; others are noise."""
    gen = torch.Generator().manual_seed(seed)
    points = torch.rand(1, n_queries, NV, 2, generator=gen)
    logits = torch.full((1, n_queries, len(CLASSES)), -8.0)
    for g, q in enumerate(query_of_gt):
        points[0, q] = target["points"][g]
        logits[0, q, target["labels"][g]] = 8.0
    return {"pred_logits": logits, "pred_points": points}


# --------------------------------------------------------------------------- permutations


def test_gt_permutations_matches_map_elements_and_pads_open():
    target = make_target(LABELS)
    padded, valid = gt_permutations(target["points"], target["closed"])
    assert padded.shape == (3, 2 * NV, NV, 2) and valid.shape == (3, 2 * NV)
    assert valid.sum(1).tolist() == [2 * NV, 2, 2]
    for g in range(3):
        expected = permutations(target["points"][g].numpy(), bool(target["closed"][g]))
        np.testing.assert_allclose(padded[g, valid[g]].numpy(), expected)
    # padding repeats the identity ordering, so it stays finite
    assert torch.equal(padded[1, 2:], target["points"][1].expand(2 * NV - 2, NV, 2))


def test_gt_permutations_all_open_uses_group_of_two():
    target = make_target([1, 2])
    padded, valid = gt_permutations(target["points"], target["closed"])
    assert padded.shape == (2, 2, NV, 2) and bool(valid.all())
    assert torch.equal(padded[:, 1], target["points"].flip(1))


def test_reversed_polyline_has_zero_point_cost():
    target = make_target([MapClass.DIVIDER.index])
    pred = target["points"].flip(1)  # (1, Nv, 2) drawn end to start
    cost, perm = point_cost(pred, target["points"], target["closed"])
    assert cost.item() == pytest.approx(0.0, abs=1e-6)
    assert perm.item() == 1
    plain, _ = point_cost(target["points"], target["points"], target["closed"])
    assert plain.item() == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("reverse", [False, True])
def test_rotated_closed_polygon_has_zero_point_cost(reverse: bool):
    target = make_target([MapClass.PED_CROSSING.index])
    pred = torch.roll(target["points"], shifts=-2, dims=1)  # starts at vertex 2
    if reverse:
        pred = pred.flip(1)
    cost, perm = point_cost(pred, target["points"], target["closed"])
    assert cost.item() == pytest.approx(0.0, abs=1e-6)
    padded, _ = gt_permutations(target["points"], target["closed"])
    torch.testing.assert_close(padded[0, perm.item()], pred[0])
    # the same start vertex is no free lunch for an open polyline
    as_open, _ = point_cost(pred, target["points"], torch.tensor([False]))
    assert as_open.item() > 1e-3


def test_rotated_polygon_gets_zero_loss_pts_and_full_direction_score():
    target = make_target([MapClass.PED_CROSSING.index])
    outputs = perfect_outputs(target, [0], n_queries=2)
    outputs["pred_points"][0, 0] = torch.roll(target["points"][0], shifts=3, dims=0).flip(0)
    losses = SetCriterion()(outputs, [target])
    assert losses["loss_pts"].item() == pytest.approx(0.0, abs=1e-5)
    assert losses["loss_dir"].item() == pytest.approx(-0.005 * NV, rel=1e-5)


# --------------------------------------------------------------------------- matcher


def test_perfect_predictions_match_identity_and_zero_point_loss():
    target = make_target(LABELS)
    query_of_gt = [3, 0, 1]
    outputs = perfect_outputs(target, query_of_gt)
    [(idx_pred, idx_gt, perm)] = HungarianMatcher()(outputs["pred_logits"], outputs["pred_points"], [target])
    assert dict(zip(idx_gt.tolist(), idx_pred.tolist(), strict=True)) == dict(enumerate(query_of_gt))
    assert perm.tolist() == [0, 0, 0]  # identity ordering for every GT

    criterion = SetCriterion()
    losses = criterion(outputs, [target])
    assert losses["loss_pts"].item() == pytest.approx(0.0, abs=1e-5)
    # -cos = -1 on every edge: closed polygon has Nv edges, open polylines Nv - 1; / num_gt = 3
    n_edges = NV + 2 * (NV - 1)
    assert losses["loss_dir"].item() == pytest.approx(-criterion.dir_weight * n_edges / 3, rel=1e-5)
    assert losses["loss_cls"].item() < 1e-3


def brute_force_cost(logits: torch.Tensor, points: torch.Tensor, target: dict, m: HungarianMatcher):
    """(N, G) cost from the definition, with plain loops over numpy permutation groups."""
    n, g = logits.shape[0], len(target["labels"])
    cost = np.zeros((n, g))
    for i in range(n):
        for j in range(g):
            p = torch.sigmoid(logits[i, target["labels"][j]]).item()
            pos = m.focal_alpha * (1 - p) ** m.focal_gamma * -np.log(p + 1e-8)
            neg = (1 - m.focal_alpha) * p**m.focal_gamma * -np.log(1 - p + 1e-8)
            group = permutations(target["points"][j].numpy(), bool(target["closed"][j]))
            l1 = min(np.abs(points[i].numpy() - gp).mean() for gp in group)
            cost[i, j] = m.cls_weight * (pos - neg) + m.pts_weight * l1
    return cost


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_assignment_is_optimal_vs_brute_force(seed: int):
    gen = torch.Generator().manual_seed(seed)
    n = 5
    target = make_target([0, 1, 2, 0], seed=seed + 10)
    logits = torch.randn(1, n, len(CLASSES), generator=gen) * 2
    points = torch.rand(1, n, NV, 2, generator=gen)
    matcher = HungarianMatcher()
    [(idx_pred, idx_gt, perm)] = matcher(logits, points, [target])

    cost = brute_force_cost(logits[0], points[0], target, matcher)
    np.testing.assert_allclose(matcher.cost_matrix(logits[0], points[0], target)[0].numpy(), cost, atol=1e-4)
    g = len(target["labels"])
    best = min(sum(cost[q, j] for j, q in enumerate(qs)) for qs in itertools.permutations(range(n), g))
    assert len(idx_pred) == g and sorted(idx_gt.tolist()) == list(range(g))
    assert len(set(idx_pred.tolist())) == g
    assert cost[idx_pred.numpy(), idx_gt.numpy()].sum() == pytest.approx(best, abs=1e-4)

    # the returned permutation is the closest ordering of each matched GT
    padded, valid = gt_permutations(target["points"], target["closed"])
    for q, j, p in zip(idx_pred.tolist(), idx_gt.tolist(), perm.tolist(), strict=True):
        assert valid[j, p]
        dists = (points[0, q] - padded[j]).abs().mean((1, 2)).masked_fill(~valid[j], float("inf"))
        assert dists[p].item() == pytest.approx(dists.min().item(), abs=1e-6)


def test_matcher_more_gt_than_queries_matches_every_query():
    target = make_target([0, 1, 2, 1, 2], seed=3)
    logits, points = torch.randn(1, 3, 3), torch.rand(1, 3, NV, 2)
    [(idx_pred, idx_gt, perm)] = HungarianMatcher()(logits, points, [target])
    assert sorted(idx_pred.tolist()) == [0, 1, 2] and len(set(idx_gt.tolist())) == 3
    assert perm.shape == (3,)


# --------------------------------------------------------------------------- losses


def random_outputs(b: int, n: int, aux_layers: int = 2, seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)

    def layer() -> dict:
        return {
            "pred_logits": torch.randn(b, n, len(CLASSES), generator=gen).requires_grad_(),
            "pred_points": torch.rand(b, n, NV, 2, generator=gen).requires_grad_(),
        }

    out = layer()
    out["aux_outputs"] = [layer() for _ in range(aux_layers)]
    return out


def test_loss_keys_weights_and_total():
    outputs = random_outputs(b=2, n=6)
    targets = [make_target(LABELS, seed=4), make_target([1, 2], seed=5)]
    losses = SetCriterion()(outputs, targets)
    names = ["loss_cls", "loss_pts", "loss_dir"]
    expected = set(names) | {f"{k}_{i}" for k in names for i in range(2)} | {"loss"}
    assert set(losses) == expected
    parts = sum(v for k, v in losses.items() if k != "loss")
    torch.testing.assert_close(losses["loss"], parts)

    unweighted = SetCriterion(cls_weight=1.0, pts_weight=1.0, dir_weight=1.0)(outputs, targets)
    torch.testing.assert_close(losses["loss_pts"], 5.0 * unweighted["loss_pts"])
    torch.testing.assert_close(losses["loss_dir"], 0.005 * unweighted["loss_dir"])


def test_gradients_flow_to_points_and_logits():
    outputs = random_outputs(b=2, n=6)
    targets = [make_target(LABELS, seed=6), make_target([0], seed=7)]
    SetCriterion()(outputs, targets)["loss"].backward()
    for layer in [outputs, *outputs["aux_outputs"]]:
        for key in ("pred_logits", "pred_points"):
            grad = layer[key].grad
            assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_empty_targets_give_finite_losses():
    outputs = random_outputs(b=2, n=4)
    losses = SetCriterion()(outputs, [make_target(LABELS, seed=8), empty_target()])
    assert all(torch.isfinite(v) for v in losses.values())

    outputs = random_outputs(b=2, n=4, seed=1)
    losses = SetCriterion()(outputs, [empty_target(), empty_target()])
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses["loss_pts"].item() == 0.0 and losses["loss_dir"].item() == 0.0
    assert losses["loss_cls"].item() > 0  # every query is pushed towards background
    losses["loss"].backward()
    assert outputs["pred_logits"].grad.abs().sum() > 0


def test_cls_loss_lower_for_correct_class():
    # One GT so the matcher cannot dodge by pairing the GT with another query of the right class.
    target = make_target([MapClass.DIVIDER.index], seed=9)
    good = perfect_outputs(target, [0], n_queries=3)
    bad = perfect_outputs(target, [0], n_queries=3)
    bad["pred_logits"][0, 0] = good["pred_logits"][0, 0].roll(1)  # confident stop_line instead
    criterion = SetCriterion()
    loss_good, loss_bad = criterion(good, [target]), criterion(bad, [target])
    assert loss_good["loss_pts"].item() == pytest.approx(0.0, abs=1e-5)  # same (perfect) match in both
    assert loss_bad["loss_pts"].item() == pytest.approx(0.0, abs=1e-5)
    assert loss_good["loss_cls"] < loss_bad["loss_cls"]

    # a softer, less confident version: the logit of the right class raised
    logits = torch.zeros(1, 3, len(CLASSES))
    right, wrong = logits.clone(), logits.clone()
    right[0, 0, MapClass.DIVIDER.index] = 2.0
    wrong[0, 0, MapClass.PED_CROSSING.index] = 2.0
    points = good["pred_points"]
    loss_right = criterion({"pred_logits": right, "pred_points": points}, [target])["loss_cls"]
    loss_wrong = criterion({"pred_logits": wrong, "pred_points": points}, [target])["loss_cls"]
    assert loss_right < loss_wrong


def test_edge_vectors_closing_edge_only_for_closed():
    pts = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]]).repeat(2, 1, 1)
    edges, mask = edge_vectors(pts, torch.tensor([True, False]))
    torch.testing.assert_close(edges[0], torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]))
    assert mask.tolist() == [[True, True, True], [True, True, False]]
