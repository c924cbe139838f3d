"""The comparison pictures: predictions are drawn over the cameras and the BEV, not only the GT."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared.data.loader import V2IDataset
from shared.data.viz import PANEL_WIDTH, sample_figure
from shared.map_elements import MapElement


def shifted(e: MapElement, dy: float) -> MapElement:
    """The element moved sideways in the ego frame, so its lines land on pixels the GT leaves."""
    return MapElement(e.cls, e.points[:, :2] + np.array([0.0, dy]))


def test_predictions_are_drawn_on_every_panel(small_dataset: Path) -> None:
    ds = V2IDataset(small_dataset, split="val")
    sample = ds[0]
    assert sample.gt, "the fixture's sample should hold map elements"
    front = ds.load_image(sample.front)
    roadside = [ds.load_image(r.view) for r in sample.roadside]

    bare = sample_figure(sample, front, roadside)
    none = sample_figure(sample, front, roadside, predictions=[])
    drawn = sample_figure(sample, front, roadside, predictions=[shifted(e, 1.5) for e in sample.gt])

    assert bare.shape == drawn.shape == none.shape
    changed = np.any(drawn != none, axis=-1)  # (H, W): the pixels the predictions painted
    cameras, bev = changed[:, :PANEL_WIDTH], changed[:, PANEL_WIDTH:]
    assert cameras[: int(front.shape[0] * PANEL_WIDTH / front.shape[1])].any(), "none on the front camera"
    assert bev.any(), "predictions missing from the BEV panel"
    pixels = drawn[:, :PANEL_WIDTH][cameras].astype(int)  # (M, 3)
    whitish = (pixels.min(-1) > 150) & (np.ptp(pixels, axis=-1) < 60)
    assert whitish.mean() > 0.3, "predictions on the cameras should be drawn in the prediction colour"
