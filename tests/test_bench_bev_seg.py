"""bench_bev_seg's per-class rows: a sharp head, a blurred one and a constant tell apart."""

from __future__ import annotations

import torch

from benchmarks.bench_bev_seg import class_rows, dilate


def line_masks() -> torch.Tensor:
    masks = torch.zeros(2, 3, 20, 20)
    masks[:, 0, 5, 2:18] = 1  # a crossing edge, a divider, a stop line per sample
    masks[:, 1, 2:18, 10] = 1
    masks[:, 2, 15, 4:8] = 1
    return masks


def test_dilate_reaches_the_given_number_of_cells() -> None:
    mask = torch.zeros(1, 9, 9, dtype=torch.bool)
    mask[0, 4, 4] = True
    assert int(dilate(mask, 1).sum()) == 9 and int(dilate(mask, 3).sum()) == 49


def test_sharp_blurred_and_constant_heads() -> None:
    masks = line_masks()
    sharp = class_rows((masks * 2 - 1) * 8, masks, pos_weight=4.0)
    blurred_mask = torch.stack([dilate(masks[:, k] > 0, 2) for k in range(3)], 1).float()
    blurred = class_rows((blurred_mask * 2 - 1) * 8, masks, pos_weight=4.0)
    constant = class_rows(torch.zeros_like(masks), masks, pos_weight=4.0)
    for cls in ("ped_crossing", "divider", "stop_line"):
        assert sharp[cls]["iou_at_0.5"] == 1.0 and sharp[cls]["p_near_lines"] < 0.01
        assert sharp[cls]["bce"] < sharp[cls]["bce_constant"]
        assert blurred[cls]["p_on_lines"] > 0.99 and blurred[cls]["p_near_lines"] > 0.5
        assert blurred[cls]["iou_at_0.5"] < 0.5 and blurred[cls]["p_elsewhere"] < 0.01
        assert constant[cls]["iou_at_0.5"] == 0.0 and constant[cls]["p_on_lines"] == 0.5
