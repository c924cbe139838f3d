"""The RSU's ground tile: rendering from its cameras, reading strips from it, the refiner on it."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import torch

from benchmarks.bench_tile import measure
from shared.checkpoint import load_pipeline
from shared.geometry import BevGrid
from shared.map_elements import MapClass, MapElement
from shared.model.inputs import MEAN, STD
from shared.pipeline.config import PipelineConfig
from shared.pipeline.ground_tile import TileView, cell_centres, render_tile, tile_grid
from shared.pipeline.strip_refiner import StripRefiner
from shared.training.evaluate import run_evaluation
from shared.training.fit import FitConfig, fit_heads
from shared.training.train import train
from tests.test_refiner import CAM_FROM_EGO, INTRINSICS
from tests.test_training import tiny_cfg

GRID = BevGrid(10.0, 10.0, 10.0, 10.0, 0.5)  # 40 x 40 cells
# a camera straight down from height h over grid (cx, 0): image right = grid -y, image down = grid -x
DOWN = torch.tensor([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
K = torch.tensor([[50.0, 0.0, 64.0], [0.0, 50.0, 32.0], [0.0, 0.0, 1.0]])  # a 128 x 64 image


def looking_down(cx: float, height: float) -> torch.Tensor:
    pose = torch.eye(4)
    pose[:3, :3] = DOWN
    pose[:3, 3] = -DOWN @ torch.tensor([cx, 0.0, height])
    return pose


def normalized(grey: torch.Tensor) -> torch.Tensor:
    """(H, W) grey levels 0..255 -> (3, H, W) as ``image_tensor`` normalizes an image."""
    return (grey[None] - torch.from_numpy(MEAN)[:, None, None]) / torch.from_numpy(STD)[:, None, None]


def test_render_tile_puts_each_pixel_on_its_ground_cell_from_the_nearest_camera() -> None:
    left_bright = torch.full((64, 128), 40.0)
    left_bright[:, :64] = 200.0  # u < 64 <=> grid y > 0 for these cameras
    flat = torch.full((64, 128), 120.0)
    images = torch.stack([normalized(left_bright), normalized(flat), torch.zeros(3, 64, 128)])
    poses = torch.stack([looking_down(0.0, 10.0), looking_down(3.0, 30.0), torch.eye(4)])
    tile = render_tile(images, K.expand(3, 3, 3), poses, torch.tensor([True, True, False]), GRID)
    assert tile.shape == (40, 40) and tile.dtype == torch.uint8
    xy = cell_centres(GRID)[:, :2].view(40, 40, 2)
    x, y = xy[..., 0], xy[..., 1]
    near = (x.abs() < 6.0) & (y.abs() < 12.0)  # in the low camera's view (|x| < 6.4 m)
    assert (tile[near & (y > 0.5)] == 200).all() and (tile[near & (y < -0.5)] == 40).all()
    # beyond the low camera the high one (the next nearest that sees the cell) gives it
    far = (x > 6.6) & (x < 9.0)
    assert far.any() and (tile[far] == 120).all()
    # the padding camera sees nothing, and nothing sees what lies outside both views
    alone = render_tile(images[:1], K[None], poses[:1], torch.tensor([True]), GRID)
    assert (alone[x.abs() > 6.6] == 0).all() and (alone[near] > 0).all()


def test_strips_read_the_tile_under_ego_points_through_the_pose() -> None:
    tile = torch.full((40, 40), 50, dtype=torch.uint8)
    xy = cell_centres(GRID)[:, :2].view(40, 40, 2)
    tile[(xy[..., 0] - 2.25).abs() < 0.1] = 250  # one bright row of cells, at grid x = 2.25 m
    tile[:, :4] = 0  # grid y > 8 m: unseen
    # the ego 1 m ahead of the grid origin, heading along grid +y: ego (a, b) is grid (1 - b, a)
    grid_from_ego = torch.eye(4)
    grid_from_ego[:2, :2] = torch.tensor([[0.0, -1.0], [1.0, 0.0]])
    grid_from_ego[0, 3] = 1.0
    ground = torch.tensor([[[[0.0, -1.25], [0.0, -3.0], [9.0, -1.25], [30.0, 0.0]]]])  # (1, 1, 4, 2)
    got = TileView(tile, GRID, grid_from_ego).strips(ground)  # (1, 2, 1, 4)
    grey, seen = got[0, 0, 0], got[0, 1, 0]
    assert seen.tolist() == [1.0, 1.0, 0.0, 0.0]  # grid y 9 m (unseen), 30 m (off the tile)
    torch.testing.assert_close(grey, torch.tensor([250 / 255, 50 / 255, 0.0, 0.0]))


class Peaked(StripRefiner):
    """A refiner sure that every marking lies at the far end of its strips."""

    def forward(self, strips: torch.Tensor, classes: torch.Tensor) -> torch.Tensor:
        logits = torch.full(strips[:, 0].shape, -20.0)
        logits[..., -1] = 20.0
        return logits


def test_a_point_only_the_tile_sees_is_moved_and_without_a_tile_it_stays() -> None:
    refiner = Peaked(4, 3, 0.2, 0.1, rsu_tile=True)
    behind = MapElement(MapClass.DIVIDER, np.array([[-6.0, 0.0], [-4.0, 0.0]]))  # the front camera: no
    image = torch.zeros(3, 64, 128)
    grid_from_ego = torch.eye(4)
    tile = TileView(torch.full((40, 40), 90, dtype=torch.uint8), GRID, grid_from_ego)
    _, _, _, strips = refiner.strips_of([behind], image, INTRINSICS, CAM_FROM_EGO, tile)
    assert strips.shape == (1, 6, 3, 5) and (strips[:, 3] == 0).all() and (strips[:, 5] == 1).all()
    (moved,), _ = refiner.place([behind], image, INTRINSICS, CAM_FROM_EGO, tile)
    np.testing.assert_allclose(moved.points[:, 1], 0.2, atol=1e-6)  # 0.2 m to the left
    (kept,), _ = refiner.place([behind], image, INTRINSICS, CAM_FROM_EGO, None)
    np.testing.assert_allclose(kept.points[:, 1], 0.0, atol=1e-6)
    assert (
        StripRefiner(4, 3, 0.2, 0.1).strips_of([behind], image, INTRINSICS, CAM_FROM_EGO, tile)[3].shape[1]
        == 4
    )


def test_refiners_fitted_with_the_tile_serve_with_the_rsu_and_with_the_link_down(
    small_dataset: Path, tmp_path: Path
) -> None:
    ckpt = train(tiny_cfg(), small_dataset, tmp_path / "run", max_steps=2, progress=False)
    out = tmp_path / "tiled.pt"
    head = {"width": 4, "points": 8, "rsu_tile_m": 0.5}
    profile = PipelineConfig(place_top_k=3, strip_passes=1)
    cfg = FitConfig(
        rescorer={"head": {"hidden": 8}, "steps": 2, "every": 1},
        strip_refiner={"head": head, "steps": 3, "every": 1, "match_m": 1e3},
        profiles={"default": profile},
        placement_scorer={"profile": "default"},
    )
    records = fit_heads(ckpt, [small_dataset], out, cfg, stop="strip_refiner", progress=False)
    assert records["strip_refiner"]["elements"] > 0
    pipeline, _ = load_pipeline(out)
    assert pipeline.tile_grid == tile_grid(pipeline.network.cfg.rsu_bev.to_grid(), 0.5)
    assert pipeline.heads.strip_refiner.body[0].in_channels == 6 + 3  # front 4, tile 2, the class one-hot
    for mode in ("vi", "v"):
        metrics = run_evaluation(out, small_dataset, mode, tmp_path / mode, pictures=1, progress=False)
        assert metrics["pipeline"]["strip_passes"] == 1
    # a V&I picture comes with the tile the refiner read; with the link down there is none
    (tile_png,) = (tmp_path / "vi").glob("*_vi_tile.png")
    assert cv2.imread(str(tile_png)).shape[2] == 3 and not list((tmp_path / "v").glob("*_tile.png"))
    frames = json.loads((tmp_path / "vi" / "predictions.json").read_text())["frames"]
    assert all(len(v["pts"]) == 8 for v in frames[0]["vectors"][: profile.place_top_k])
    # bench_tile measures what the tile of this file costs on the link and at both ends
    cost = measure(out, small_dataset, every=1)
    assert cost["tiles"] == 3 and cost["tile_cells"] == [160, 160] and cost["bytes"]["p50"] > 1000
    assert 0 < cost["seen"]["p50"] < 1 and cost["mbps_at_1hz"] > 0
