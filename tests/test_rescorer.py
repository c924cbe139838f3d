"""Learned pair scores: the features, the greedy labels and the fit (`v2i fit` end to end:
tests/test_fit.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from shared.geometry import BevGrid
from shared.map_elements import CLASSES, MapClass, MapElement
from shared.pipeline.rescorer import (
    NUM_FEATURES,
    duplicate_cues,
    num_features,
    pair_features,
    pair_parts,
    shifted_support,
)
from shared.training.fit_rescorer import PairRows, fit, greedy_labels

GRID = BevGrid(front=30, rear=30, left=15, right=15, resolution=0.5)  # 120 x 60 cells


def outputs_with(points: torch.Tensor, logits: torch.Tensor, seg: torch.Tensor) -> list[dict]:
    """Two decoder layers' outputs, the first with its points 0.5 m behind the last's."""
    prev = {"pred_logits": logits - 1.0, "pred_points": points - torch.tensor([0.5 / 60, 0.0])}
    return [prev, {"pred_logits": logits, "pred_points": points, "bev_seg": seg}]


def test_features_have_their_documented_shape_and_the_duplicate_cues() -> None:
    b, n, k, nv = 2, 5, len(CLASSES), 6
    torch.manual_seed(0)
    points = torch.rand(b, n, nv, 2)
    points[:, 1] = points[:, 0]  # instance 1 is a copy of instance 0
    logits = torch.randn(b, n, k)
    logits[:, 0], logits[:, 1] = 3.0, 1.0  # the copy scores lower in every class
    seg = torch.randn(b, k, 120, 60)
    feats, base = pair_features(outputs_with(points, logits, seg), GRID, torch.tensor([True, False]), 0.5)
    assert feats.shape == (b, n, k, NUM_FEATURES) and base.shape == (b, n, k)
    assert torch.isfinite(feats).all()
    cues = duplicate_cues(base[..., 0], torch.zeros(b, n, n) + 5.0 * (1 - torch.eye(n)))
    assert (cues[..., 1] == 0).all()  # 5 m apart: no duplicates
    chamfer = torch.full((b, n, n), 5.0)
    chamfer[:, 0, 1] = chamfer[:, 1, 0] = 0.0
    cues = duplicate_cues(base[..., 0], chamfer)
    assert cues[0, 1, 1] == 1 and cues[0, 1, 0] == pytest.approx(float(base[0, 0, 0]))  # the copy
    assert cues[0, 0, 1] == 0 and cues[0, 0, 3] == 0  # the original: no better duplicate, ranked first
    assert feats[0, 0, 0, -4] == 1 and feats[1, 0, 0, -4] == 0  # the RSU flag, per item


def test_network_features_are_the_instance_feature_and_the_bev_along_the_element() -> None:
    b, n, k, nv, c = 1, 2, len(CLASSES), 6, 4
    x = torch.linspace(0.2, 0.8, nv)
    on_line = 1 - 31.5 / 60  # normalized y of column 31's centre (column 0 at the left)
    points = torch.stack(
        [torch.stack([x, torch.full_like(x, on_line)], -1), torch.stack([x, torch.full_like(x, 0.2)], -1)]
    )[None]  # (1, 2, Nv, 2): instance 0 on the column, instance 1 far from it
    outputs = outputs_with(points, torch.zeros(b, n, k), torch.zeros(b, k, 120, 60))
    bev = torch.zeros(b, c, 120, 60)
    bev[0, 2, :, 31] = 1.0  # channel 2 marks column 31
    outputs[-1]["instance_features"] = torch.arange(n * c, dtype=torch.float32).view(b, n, c)
    outputs[-1]["bev"] = bev
    feats, _ = pair_features(outputs, GRID, torch.tensor([True]), 0.5, network_features=True)
    assert feats.shape == (b, n, k, num_features(c, True)) == (b, n, k, NUM_FEATURES + 3 * c)
    network = feats[0, :, 0, 12 : 12 + 3 * c]  # after the 12 cues every class shares
    torch.testing.assert_close(network[:, :c], outputs[-1]["instance_features"][0])
    mean, peak = network[:, c : 2 * c], network[:, 2 * c :]
    assert mean[0, 2] == pytest.approx(1.0, abs=1e-4) and peak[0, 2] == pytest.approx(1.0, abs=1e-4)
    assert peak[1].abs().max() == 0 and mean[0, [0, 1, 3]].abs().max() == 0  # nothing elsewhere
    torch.testing.assert_close(feats[:, :, 1, 12 : 12 + 3 * c], feats[:, :, 0, 12 : 12 + 3 * c])


def test_shifted_support_finds_the_line_beside_an_element() -> None:
    seg = torch.full((1, 3, 120, 60), -8.0)
    seg[0, 1, :, 31] = 8.0  # a divider along column 31 (column 0 at the left)
    x = torch.linspace(0.2, 0.8, 6)
    on_line = 1 - 31.5 / 60  # normalized y of the column's centre
    points = torch.stack([x, torch.full_like(x, on_line - 1.0 / 30)], -1)[None, None]  # 1 m right of it
    shifted = shifted_support(seg, points, GRID)[0, 0, 1]  # (4,): forward, back, left, right
    assert shifted[2] > 0.9 and shifted[3] < 0.1 and shifted[0] < 0.1


def test_greedy_labels_follow_the_evaluation_matching() -> None:
    line = np.stack([np.linspace(0, 10, 5), np.zeros(5)], -1)
    gt = [MapElement(MapClass.DIVIDER, line)]
    points = np.stack([line, line, line + [0, 0.3], line + [0, 5.0]])  # (4 instances, 5, 2)
    base = np.zeros((4, len(CLASSES)))
    k = CLASSES.index(MapClass.DIVIDER)
    base[:, k] = [0.9, 0.8, 0.7, 0.6]
    labels = greedy_labels(points, base, gt)  # (4, K, 3): thresholds 0.2, 0.5, 1.0
    assert labels[0, k].all()  # on the GT, first in line
    assert not labels[1, k].any()  # its duplicate: the GT is taken
    assert not labels[3, k].any()  # 5 m away
    assert not labels[:, [c for c in range(len(CLASSES)) if c != k]].any()  # no GT of the other classes
    base[:, k] = [0.5, 0.4, 0.95, 0.6]  # the 0.3 m copy now comes first: a TP from 0.5 m on
    labels = greedy_labels(points, base, gt)
    assert labels[2, k].tolist() == [False, True, True] and labels[0, k].tolist() == [True, False, False]


def test_fit_learns_which_pairs_are_true() -> None:
    torch.manual_seed(1)
    features = torch.randn(20000, NUM_FEATURES)
    truth = (features[:, 3] + 0.5 * features[:, 7] > 1.0).float()
    labels = truth[:, None].expand(-1, 3).contiguous()
    features[:, 20] = 0.0  # constant in the fit, as a vehicle-only network's RSU flag
    rescorer, loss = fit(PairRows.dense(features), labels, hidden=16, steps=300)
    assert rescorer.std[20] == 1.0  # keeps its scale: a 1 in service is one unit, not a thousand
    prior = float(torch.nn.functional.binary_cross_entropy(labels.mean().expand_as(labels), labels))
    assert loss < 0.5 * prior
    scores = rescorer.scores(features).detach()
    assert scores[truth == 1].mean() > 0.7 > 0.1 > scores[truth == 0].mean()


def test_pair_rows_hold_each_instance_once_and_give_the_dense_rows() -> None:
    torch.manual_seed(2)
    points = torch.rand(2, 5, 10, 2)
    outputs = outputs_with(points, torch.randn(2, 5, 3), torch.randn(2, 3, 120, 60))
    outputs[-1]["instance_features"] = torch.randn(2, 5, 8)
    outputs[-1]["bev"] = torch.randn(2, 8, 120, 60)
    present = torch.tensor([True, False])
    dense, _ = pair_features(outputs, GRID, present, 0.5, network_features=True)  # (B, N, K, F)
    shared, own, _ = pair_parts(outputs, GRID, present, 0.5, network_features=True)
    rows = PairRows(shared.flatten(0, 1), own.flatten(0, 2), 3)
    flat = dense.flatten(0, 2)
    assert len(rows) == len(flat) == 30 and rows.instance.shape[0] == 10 and rows.width == flat.shape[1]
    picked = torch.tensor([0, 1, 2, 7, 29, 14])
    assert torch.equal(rows[picked], flat[picked])
    mean, std = rows.moments()
    assert torch.allclose(mean, flat.mean(0), atol=1e-5) and torch.allclose(std, flat.std(0), atol=1e-4)
