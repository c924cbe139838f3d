"""Ground-strip refinement: the strip geometry, the sampling and the fit (`v2i fit` end to end:
tests/test_fit.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from shared.map_elements import MapClass, MapElement
from shared.model.projection import project_points
from shared.pipeline.strip_refiner import (
    StripRefiner,
    element_normals,
    filled_shifts,
    offsets,
    sample_strips,
    strip_points,
)
from shared.training.fit_strip_refiner import StripExamples, fit, mean_error, normal_offsets

# a camera 1.5 m over the ego origin looking along x (OpenCV optical frame: x right, y down)
ROTATION = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
CAM_FROM_EGO = torch.eye(4)
CAM_FROM_EGO[:3, :3] = ROTATION
CAM_FROM_EGO[:3, 3] = -ROTATION @ torch.tensor([0.0, 0.0, 1.5])
INTRINSICS = torch.tensor([[80.0, 0.0, 64.0], [0.0, 80.0, 32.0], [0.0, 0.0, 1.0]])  # a 128 x 64 image


def test_offsets_are_symmetric_with_zero_in_the_middle() -> None:
    grid = offsets(1.6, 0.1)
    assert len(grid) == 33 and grid[16] == 0 and torch.allclose(grid, -grid.flip(0))


def test_normals_are_unit_and_left_of_the_direction_of_travel() -> None:
    line = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
    square = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]])  # counter-clockwise
    along = element_normals(line, torch.tensor([False]))
    assert torch.allclose(along, torch.tensor([0.0, 1.0]).expand(1, 3, 2))  # ends too: one-sided
    ring = element_normals(square, torch.tensor([True]))
    assert torch.allclose(ring.norm(dim=-1), torch.ones(1, 4))
    inward = (square.mean(1, keepdim=True) - square) * ring
    assert (inward.sum(-1) > 0).all()  # left of a counter-clockwise ring is its inside
    strips = strip_points(line, along, offsets(0.2, 0.1))
    assert strips.shape == (1, 3, 5, 2) and torch.allclose(strips[0, 1, :, 1], torch.arange(-2, 3) * 0.1)


def test_strips_sample_the_pixels_the_points_project_to() -> None:
    h, w = 64, 128
    v, u = torch.meshgrid(torch.arange(h).float() + 0.5, torch.arange(w).float() + 0.5, indexing="ij")
    image = torch.stack([u, v, torch.zeros_like(u)])  # each pixel holds its own centre
    points = torch.tensor([[[6.0, -1.0], [8.0, 0.0], [10.0, 1.0]], [[-5.0, 0.0], [-6.0, 0.0], [-7.0, 0.0]]])
    strips = strip_points(points, element_normals(points, torch.tensor([False, False])), offsets(0.2, 0.1))
    got = sample_strips(image, INTRINSICS, CAM_FROM_EGO, strips)  # (E, 4, P, T)
    assert got.shape == (2, 4, 3, 5)
    ground = torch.cat([strips[0].reshape(-1, 2), torch.zeros(15, 1)], 1)
    uv, seen = project_points(ground, INTRINSICS[None, None], CAM_FROM_EGO[None, None], (h, w))
    assert seen.all()
    torch.testing.assert_close(got[0, :2].permute(1, 2, 0).reshape(-1, 2), uv[0, 0], atol=1e-3, rtol=0)
    assert (got[0, 3] == 1).all() and (got[1] == 0).all()  # behind the camera: unseen and zero


def test_shifts_read_the_peak_and_leave_unseen_or_flat_points() -> None:
    refiner = StripRefiner(4, 3, 0.2, 0.1)
    logits = torch.full((1, 3, 5), -20.0)
    logits[0, :, 4] = 20.0  # every point: the marking 0.2 m to the left
    logits[0, 2] = 0.0  # a flat strip: no clear peak
    shifts = refiner.shifts(logits, torch.tensor([[True, False, True]]))
    torch.testing.assert_close(shifts, torch.tensor([[0.2, 0.0, 0.0]]))


def test_unsure_points_follow_their_sure_neighbours() -> None:
    shift = torch.tensor([[0.0, 0.4, 0.0, 0.0, 0.8, 0.0], [0.0, 0.5, 0.0, 0.0, 0.0, 0.0]])
    sure = torch.tensor([[False, True, False, False, True, False], [False, True, False, False, False, False]])
    filled = filled_shifts(shift, sure)
    # between two sure points linearly, past the first and the last the nearest one's shift
    torch.testing.assert_close(
        filled[0], torch.tensor([0.4, 0.4, 0.5333, 0.6667, 0.8, 0.8]), atol=1e-4, rtol=0
    )
    torch.testing.assert_close(filled[1], shift[1])  # one sure point is not enough to follow
    # only the classes named follow; the others keep the network's placement where unsure
    refiner = StripRefiner(4, 6, 1.0, 0.1)
    logits = torch.full((2, 6, 21), -20.0)
    logits[:, :, -1] = 20.0  # the marking 1 m to the left ...
    logits[:, 2:] = 0.0  # ... at the first two points; the rest flat (peak 1/21), unsure
    seen = torch.ones(2, 6, dtype=torch.bool)
    classes = torch.tensor([MapClass.DIVIDER.index, MapClass.STOP_LINE.index])
    got = refiner.shifts(logits, seen, classes, fill_unsure=(MapClass.DIVIDER,))
    torch.testing.assert_close(got, torch.tensor([[1.0] * 6, [1.0, 1.0, 0, 0, 0, 0]]))
    torch.testing.assert_close(refiner.shifts(logits, seen, classes), got[[1, 1]])  # none named: none follows


def test_each_pass_reads_the_strips_again_where_the_last_one_put_the_points() -> None:
    torch.manual_seed(0)
    once = StripRefiner(4, 6, 0.8, 0.1).eval()
    with torch.no_grad():
        once.head.weight.mul_(300.0)  # peaked strips: every seen point moves
    line = MapElement(MapClass.DIVIDER, np.array([[5.0, 1.0], [15.0, 1.5]]))
    image = torch.rand(3, 64, 128)
    first, _ = once.place([line], image, INTRINSICS, CAM_FROM_EGO)
    again, cues = once.place(first, image, INTRINSICS, CAM_FROM_EGO)
    got, got_cues = once.place([line], image, INTRINSICS, CAM_FROM_EGO, passes=2)
    assert not np.allclose(again[0].points, first[0].points)  # the second pass moved them on
    np.testing.assert_allclose(got[0].points, again[0].points, atol=1e-6)
    torch.testing.assert_close(got_cues, cues)  # the last pass's cues
    assert once.place([], image, INTRINSICS, CAM_FROM_EGO, passes=2)[0] == []


def test_normal_offsets_measure_across_and_refuse_points_past_the_end() -> None:
    truth = MapElement(MapClass.DIVIDER, np.array([[0.0, 0.5], [10.0, 0.5]]))
    points = np.array([[2.0, 0.0], [5.0, 0.0], [12.0, 0.0]])
    across, usable = normal_offsets(points, np.tile([0.0, 1.0], (3, 1)), truth, 1.6)
    np.testing.assert_allclose(across[:2], [0.5, 0.5])
    assert usable.tolist() == [True, True, False]  # 2 m past the GT's end: no place on it


def synthetic_examples(count: int, refiner: StripRefiner, seed: int = 0) -> StripExamples:
    """Strips of a dark road with one bright column: the marking, at a random offset per element."""
    gen = torch.Generator().manual_seed(seed)
    t = len(refiner.along_normal)
    bins = torch.randint(2, t - 2, (count,), generator=gen)
    strips = torch.randn(count, 4, refiner.points, t, generator=gen) * 0.2
    strips[:, 3] = 1.0
    strips[torch.arange(count), :3, :, bins] += 2.0
    return StripExamples(
        strips.half(),
        torch.randint(0, 3, (count,), generator=gen),
        refiner.along_normal[bins][:, None].expand(count, refiner.points).clone(),
        torch.ones(count, refiner.points, dtype=torch.bool),
    )


def test_fit_learns_where_the_marking_lies() -> None:
    torch.manual_seed(0)
    refiner = StripRefiner(8, 6, 0.8, 0.1)
    examples = synthetic_examples(256, refiner)
    before = mean_error(refiner.eval(), examples)
    after = fit(refiner, examples, steps=150, batch=64)
    held_out = mean_error(refiner, synthetic_examples(64, refiner, seed=1))
    assert before > 0.3 and after < 0.1 and held_out < 0.1, (before, after, held_out)


def vectors(out_dir: Path) -> list:
    return json.loads((out_dir / "predictions.json").read_text())["frames"]
