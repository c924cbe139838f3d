"""Network outputs -> scored vector maps (scores.py), and map elements -> the raster targets
the line heads and the RSU confidence learn (inputs.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from shared.checkpoint import CheckpointError, load_pipeline
from shared.geometry import BevGrid, Pose
from shared.map_elements import MapClass, MapElement
from shared.model.inputs import rasterize, relevance_mask, rsu_line_masks
from shared.pipeline.config import PipelineConfig
from shared.pipeline.scores import line_scores, line_support, top_elements
from shared.training.train import train
from tests.test_training import tiny_cfg


def test_top_elements_in_metres() -> None:
    grid = BevGrid()
    logits = torch.full((1, 4, 3), -5.0)
    logits[0, 2, 1] = 3.0  # instance 2 is a confident divider
    points = torch.full((1, 4, 5, 2), 0.5)
    points[0, 2, :, 0] = torch.linspace(0.5, 1.0, 5)  # from the ego origin to the front edge
    out = top_elements(line_scores(logits, points), points, grid, top_k=3)[0]
    assert len(out) == 3
    best, score = out[0]
    assert best.cls.value == "divider" and score == pytest.approx(torch.sigmoid(torch.tensor(3.0)).item())
    np.testing.assert_allclose(best.points[[0, -1]], [[0.0, 0.0], [30.0, 0.0]], atol=1e-5)


def test_line_support_reads_the_bev_line_head_where_the_element_lies() -> None:
    grid = BevGrid(resolution=0.5)  # 60 x 30 m, 120 x 60 cells
    crossing = MapElement(
        MapClass.PED_CROSSING, np.array([[10.0, -5.0], [10.0, 5.0], [13.0, 5.0], [13.0, -5.0]])
    )
    divider = MapElement(MapClass.DIVIDER, np.array([[-20.0, 2.5], [25.0, 2.5]]))
    mask = torch.from_numpy(rasterize([crossing, divider], grid))[None]  # (1, K, H, W)
    logits = mask * 20.0 - 10.0  # the line head certain of exactly these lines
    on = [e.resampled(10) for e in (crossing, divider)]
    off = [on[0] + [6.0, 0.0], on[1] + [0.0, -4.0]]  # the same shapes 6 m ahead / 4 m aside
    points = torch.tensor(grid.normalize(np.stack(on + off)), dtype=torch.float32)[None]  # (1, 4, 10, 2)
    support = line_support(logits, points)[0]  # (4, K)
    cross, div = MapClass.PED_CROSSING.index, MapClass.DIVIDER.index
    # a one-cell line read bilinearly: about half where the element runs on a cell edge
    assert support[0, cross] > 0.4 and support[1, div] > 0.4
    assert support[2, cross] < 0.05 and support[3, div] < 0.05
    assert support[1, cross] < 0.2  # the divider's points are not on any crossing outline
    # in the scores: with the same class logit the element on its line ranks first
    cls = torch.full((1, 4, 3), -6.0)
    cls[0, [1, 3], div] = 2.0
    ranked = top_elements(line_scores(cls, points, logits, 0.5), points, grid, top_k=2)[0]
    np.testing.assert_allclose(ranked[0][0].points, on[1], atol=1e-4)
    assert ranked[0][1] > ranked[1][1]
    plain = top_elements(line_scores(cls, points), points, grid, top_k=2)[0]
    assert plain[0][1] == plain[1][1]  # without the evidence the two tie


def test_line_evidence_needs_a_trained_line_head(small_dataset: Path, tmp_path: Path) -> None:
    untrained = train(
        tiny_cfg(loss={"seg": 0.0}), small_dataset, tmp_path / "run", max_steps=1, progress=False
    )
    pipeline, _ = load_pipeline(untrained)  # a network without fitted heads: its class scores
    assert pipeline.cfg.scores == "class"
    with pytest.raises(
        CheckpointError, match="line_evidence read the BEV line head, which this network never"
    ):
        load_pipeline(untrained, PipelineConfig(scores="line_evidence"))


def test_rasterized_lines_land_on_their_cells() -> None:
    grid = BevGrid(resolution=1.0)
    divider = MapElement(MapClass.DIVIDER, np.array([[-10.0, 2.5], [20.0, 2.5]]))  # along x at y = 2.5
    mask = rasterize([divider], grid)
    assert mask.shape == (3, 60, 30) and mask[MapClass.PED_CROSSING.index].sum() == 0
    rows, cols = np.nonzero(mask[MapClass.DIVIDER.index])
    centers = grid.grid_to_metric(np.stack([rows, cols], axis=1))
    assert np.all(np.abs(centers[:, 1] - 2.5) <= 1.0)
    assert centers[:, 0].min() <= -9 and centers[:, 0].max() >= 19
    # a line through cell centres marks exactly those cells, none beside them
    mid = MapElement(MapClass.DIVIDER, np.array([[-9.5, 2.5], [19.5, 2.5]]))  # centres of col 12, rows 39..10
    rows, cols = np.nonzero(rasterize([mid], grid)[MapClass.DIVIDER.index])
    assert set(cols.tolist()) == {12} and (rows.min(), rows.max()) == (10, 39)


def test_relevance_mask_marks_the_map_in_the_rsu_grid() -> None:
    grid = BevGrid(front=20, rear=20, left=20, right=20, resolution=1.0)
    world_from_grid = Pose.planar(100.0, 50.0, 0.0)
    divider = MapElement(MapClass.DIVIDER, np.array([[90.0, 45.0], [110.0, 45.0]]))  # grid y = -5
    zebra = np.array([[105.0, 58.0], [109.0, 58.0], [109.0, 62.0], [105.0, 62.0]])  # grid x 5..9, y 8..12
    mask = relevance_mask([divider, MapElement(MapClass.PED_CROSSING, zebra)], grid, world_from_grid)
    assert mask.shape == grid.shape and set(np.unique(mask)) == {0.0, 1.0}
    at = grid.metric_to_grid(np.array([[0.0, -5.0], [7.0, 10.0], [-15.0, 15.0]])).astype(int)
    on_line, inside_zebra, far = (mask[r, c] for r, c in at)
    assert on_line == 1 and inside_zebra == 1 and far == 0  # the crossing is filled, not just outlined
    assert mask.mean() < 0.2


def test_rsu_line_masks_draw_each_class_in_the_rsu_grid() -> None:
    grid = BevGrid(front=20, rear=20, left=20, right=20, resolution=1.0)
    world_from_grid = Pose.planar(100.0, 50.0, 0.0)
    # grid y = -5.5 (mid-cell), from beyond the rear edge to beyond the front edge
    divider = MapElement(MapClass.DIVIDER, np.array([[70.0, 44.5], [130.0, 44.5]]))
    zebra = np.array([[105.0, 58.0], [109.0, 58.0], [109.0, 62.0], [105.0, 62.0]])
    crossing = MapElement(MapClass.PED_CROSSING, zebra)
    masks = rsu_line_masks([divider, crossing], grid, world_from_grid)
    assert masks.shape == (3, *grid.shape) and masks[MapClass.STOP_LINE.index].sum() == 0
    # the same cells as rasterizing the elements moved into the grid frame by hand
    moved = [
        MapElement(e.cls, world_from_grid.inverse().transform_points(e.points)) for e in (divider, crossing)
    ]
    np.testing.assert_array_equal(masks, rasterize(moved, grid))
    rows, cols = np.nonzero(masks[MapClass.DIVIDER.index])
    assert set(cols.tolist()) == {25} and (rows.min(), rows.max()) == (0, 39)  # clipped at both edges
