"""Crossing refinement: the rectangle geometry, the edge targets and the fit (`v2i fit` end to
end: tests/test_fit.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from shared.map_elements import MapClass, MapElement, resample
from shared.pipeline.crossing_refiner import (
    CrossingRefiner,
    corners,
    edge_lines,
    edge_points,
    edges,
    fit_rectangle,
    moved_rectangles,
)
from shared.training.fit_crossing_refiner import edge_targets, mirror_along
from shared.training.fit_strip_refiner import StripExamples, fit, mean_error
from tests.test_refiner import CAM_FROM_EGO, INTRINSICS


def rectangle(centre: tuple[float, float], degrees: float, long_m: float, short_m: float) -> np.ndarray:
    """(4, 2) corners of a rectangle whose long side is ``long_m`` at ``degrees``."""
    t = np.deg2rad(degrees)
    u, v = np.array([np.cos(t), np.sin(t)]), np.array([-np.sin(t), np.cos(t)])
    c = np.asarray(centre)
    hu, hv = long_m / 2, short_m / 2
    return np.stack([c - u * hu - v * hv, c + u * hu - v * hv, c + u * hu + v * hv, c - u * hu + v * hv])


def same_ring(a: np.ndarray, b: np.ndarray) -> float:
    """The largest distance (m) from a corner of ``a`` to the nearest corner of ``b``."""
    return float(np.linalg.norm(a[:, None] - b[None], axis=-1).min(1).max())


@pytest.mark.parametrize("degrees", [0.0, 17.0, 80.0, 100.0, 163.0, -45.0])
def test_fit_rectangle_recovers_a_rectangle_at_any_angle(degrees: float) -> None:
    truth = rectangle((3.0, -2.0), degrees, 10.0, 4.0)
    for ring in (truth, resample(truth, 20, closed=True)):  # the GT's corners or a decoder-like ring
        rect = fit_rectangle(ring)
        assert rect[4:].tolist() == pytest.approx([5.0, 2.0], abs=0.05)
        assert same_ring(corners(rect), truth) < 0.1


def test_fit_rectangle_is_not_pulled_out_by_bulging_corners() -> None:
    truth = rectangle((0.0, 0.0), 30.0, 10.0, 4.0)
    ring = resample(truth, 40, closed=True)
    ring[::10] *= 1.15  # every corner pushed 15% outward, as the decoder's rounded rings do
    rect = fit_rectangle(ring)
    assert rect[4:].tolist() == pytest.approx([5.0, 2.0], abs=0.25)


def test_edges_face_outward_and_a_move_moves_only_that_edge() -> None:
    rect = torch.tensor([[1.0, 2.0, 1.0, 0.0, 5.0, 2.0]])  # long axis along x
    mid, normals, half_length, distance = edges(rect)
    assert mid[0].tolist() == [[6.0, 2.0], [-4.0, 2.0], [1.0, 4.0], [1.0, 0.0]]
    assert normals[0].tolist() == [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]
    assert half_length[0].tolist() == [2.0, 2.0, 5.0, 5.0] and distance[0].tolist() == [5.0, 5.0, 2.0, 2.0]
    moved = moved_rectangles(rect, torch.tensor([[1.0, 0.0, 0.0, -0.5]]))  # +u out 1 m, -v in 0.5 m
    assert same_ring(corners(moved[0].numpy()), rectangle((1.5, 2.25), 0.0, 11.0, 3.5)) < 1e-5
    pts, out, along = edge_points(rect, 5)  # (4 E, K, 2): on the edges, spanning 90% of each
    assert pts.shape == (4, 5, 2) and torch.equal(out[:, 0], normals[0])
    assert along[0].tolist() == pytest.approx([-1.8, -0.9, 0.0, 0.9, 1.8])
    assert torch.allclose(pts[0, :, 0], torch.full((5,), 6.0)) and pts[0, :, 1].tolist() == pytest.approx(
        [0.2, 1.1, 2.0, 2.9, 3.8]
    )


def test_edge_targets_measure_each_edge_to_the_gt_edge_facing_its_way() -> None:
    truth = MapElement(MapClass.PED_CROSSING, rectangle((0.0, 0.0), 0.0, 10.0, 4.0))
    predicted = torch.from_numpy(fit_rectangle(rectangle((0.5, 0.1), 0.0, 8.0, 4.4))).float()
    across, usable = edge_targets(predicted, truth, points=6, reach_m=3.0)
    # the prediction's +u end lies at 4.5 (GT 5), -u at -3.5 (GT -5), +v at 2.3 (GT 2), -v at -2.1 (GT -2)
    assert across.shape == (4, 6) and usable.all()
    assert across.mean(1).tolist() == pytest.approx([0.5, 1.5, -0.3, -0.1], abs=1e-5)
    assert float(across.std(1).max()) < 1e-5  # a parallel edge: every point moves as far
    deeper = torch.from_numpy(fit_rectangle(rectangle((0.5, 0.3), 0.0, 8.0, 5.0))).float()
    _, usable = edge_targets(deeper, truth, points=6, reach_m=3.0)  # its ends' last points lie past the GT's
    assert usable[:2].tolist() == [[True] * 5 + [False], [False] + [True] * 5] and usable[2:].all()
    _, usable = edge_targets(predicted, truth, points=6, reach_m=1.0)  # the -u end is out of reach
    assert usable.all(1).tolist() == [True, False, True, True]
    turned = torch.from_numpy(fit_rectangle(rectangle((0.0, 0.0), 40.0, 10.0, 4.0))).float()
    assert not edge_targets(turned, truth, points=6, reach_m=3.0)[1].any()  # 40 degrees off: no target


def test_the_lines_through_the_targets_move_and_turn_a_rectangle_onto_its_gt() -> None:
    gt = rectangle((0.3, -0.2), 30.0, 10.0, 4.0)
    predicted = torch.from_numpy(fit_rectangle(rectangle((0.0, 0.0), 25.0, 9.0, 4.6))).float()
    across, usable = edge_targets(predicted, MapElement(MapClass.PED_CROSSING, gt), points=16, reach_m=3.0)
    _, _, along = edge_points(predicted[None], 16)
    shift, slope, spread = edge_lines(across, usable.float(), along)
    # the edge frames mirror the ego frame: a GT turned 5 degrees counter-clockwise is slope -tan 5
    assert torch.rad2deg(-torch.atan(slope)).tolist() == pytest.approx([5.0] * 4, abs=1e-3)
    turn = (-torch.atan(slope) * spread).sum() / spread.sum()
    moved = moved_rectangles(predicted[None], shift.view(1, 4), turn.view(1))
    assert same_ring(corners(moved[0].numpy()), gt) < 0.1


def test_moves_read_the_peaks_and_leave_unseen_or_unclear_edges() -> None:
    refiner = CrossingRefiner(4, 8, 1.0, 0.1, ring_points=20)
    t = len(refiner.along_normal)
    along = torch.arange(-4.0, 4.0).repeat(4, 1)  # (4 E, K) one crossing, a point a metre
    wanted = 0.3 + 0.1 * along  # each edge's points lie on a line: 0.3 m out at the midpoint
    bins = ((wanted - refiner.along_normal[0]) / 0.1).round().long()
    logits = torch.full((4, 8, t), -10.0).scatter_(2, bins[..., None], 10.0)
    strips = torch.ones(4, refiner.channels, 8, t)
    shift, turn = refiner.moves(logits.softmax(-1), strips, along)
    assert shift[0].tolist() == pytest.approx([0.3] * 4, abs=1e-4)
    assert float(turn[0]) == pytest.approx(-np.arctan(0.1), abs=1e-4)
    strips[1, [3, 5]] = 0.0  # the -u edge unseen by both cameras: it stays
    logits[2] = 0.0  # flat logits on the +v edge: no clear peak, it stays
    shift, _ = refiner.moves(logits.softmax(-1), strips, along)
    assert shift[0].tolist() == pytest.approx([0.3, 0.0, 0.0, 0.3], abs=1e-4)


def test_refine_replaces_crossings_by_rectangles_and_leaves_the_rest() -> None:
    refiner = CrossingRefiner(4, 6, 1.0, 0.1, ring_points=20).eval()
    torch.nn.init.zeros_(refiner.head.weight)
    with torch.no_grad():
        refiner.head.bias.fill_(0.0)  # flat logits: no clear peak, so no edge moves
    line = MapElement(MapClass.DIVIDER, np.array([[5.0, 1.0], [15.0, 1.0]]))
    ring = resample(rectangle((10.0, 0.0), 90.0, 8.0, 3.0), 20, closed=True)
    crossing = MapElement(MapClass.PED_CROSSING, ring + np.random.default_rng(0).normal(0, 0.05, ring.shape))
    image = torch.rand(3, 64, 128)
    out, cues = refiner.place([line, crossing], image, INTRINSICS, CAM_FROM_EGO)
    assert out[0] is line and out[1].cls is MapClass.PED_CROSSING and len(out[1].points) == 20
    assert cues[0].tolist() == [0.0, 0.0] and cues[1, 1] > 0.5  # flat strips: spread, not pinned
    assert same_ring(corners(fit_rectangle(out[1].points)), rectangle((10.0, 0.0), 90.0, 8.0, 3.0)) < 0.2
    assert refiner.place([line], image, INTRINSICS, CAM_FROM_EGO)[0] == [line]


def test_each_pass_fits_the_rectangle_again_and_reads_its_edges_there() -> None:
    torch.manual_seed(0)
    once = CrossingRefiner(4, 6, 1.0, 0.1, ring_points=20).eval()
    with torch.no_grad():
        once.head.weight.mul_(300.0)  # peaked strips: every seen point moves
    line = MapElement(MapClass.DIVIDER, np.array([[5.0, 1.0], [15.0, 1.0]]))
    crossing = MapElement(
        MapClass.PED_CROSSING, resample(rectangle((10.0, 0.5), 85.0, 8.0, 3.0), 20, closed=True)
    )
    image = torch.rand(3, 64, 128)
    first, _ = once.place([line, crossing], image, INTRINSICS, CAM_FROM_EGO)
    again, cues = once.place(first, image, INTRINSICS, CAM_FROM_EGO)
    got, got_cues = once.place([line, crossing], image, INTRINSICS, CAM_FROM_EGO, passes=2)
    assert not np.allclose(again[1].points, first[1].points)  # the second pass moved it on
    np.testing.assert_allclose(got[1].points, again[1].points, atol=1e-5)
    torch.testing.assert_close(got_cues, cues)  # the last pass's cues, zero for the line
    assert got[0] is line


def synthetic_edges(count: int, refiner: CrossingRefiner, seed: int = 0) -> StripExamples:
    """Edge strips with a bright band (the stripes inside the crossing) that ends along a random
    line across the points (a turned edge), seen everywhere; each point's target is where it ends."""
    g = torch.Generator().manual_seed(seed)
    k, t = refiner.points, len(refiner.along_normal)
    line = torch.linspace(-1.0, 1.0, k)
    offset = (torch.rand(count, 1, generator=g) - 0.5) * 1.2 + (
        torch.rand(count, 1, generator=g) - 0.5
    ) * 0.4 * line
    inside = refiner.along_normal[None, None, :] < offset[..., None]  # (N, K, T)
    strips = torch.zeros(count, refiner.channels, k, t)
    strips[:, :3] = inside[:, None].float() + 0.1 * torch.randn(count, 3, k, t, generator=g)
    strips[:, 3] = 1.0
    kinds = torch.randint(0, 2, (count,), generator=g)
    return StripExamples(strips.half(), kinds, offset, torch.ones(count, k, dtype=torch.bool))


def test_mirror_along_reverses_the_points_and_keeps_the_offsets() -> None:
    strips, offsets = torch.arange(12.0).view(1, 1, 3, 4), torch.tensor([[0.1, 0.2, 0.3]])
    usable = torch.tensor([[True, False, True]])
    flipped, moved, kept = mirror_along(strips, offsets, usable)
    assert flipped[0, 0, 0].tolist() == [8.0, 9.0, 10.0, 11.0] and moved[0].tolist() == pytest.approx(
        [0.3, 0.2, 0.1]
    )
    assert kept.tolist() == [[True, False, True]]


def test_fit_learns_where_the_edge_lies() -> None:
    torch.manual_seed(0)
    refiner = CrossingRefiner(8, 6, 1.0, 0.1, ring_points=20)
    examples = synthetic_edges(256, refiner)
    before = mean_error(refiner.eval(), examples)
    after = fit(refiner, examples, steps=150, batch=64, mirror=mirror_along)
    held_out = mean_error(refiner, synthetic_edges(64, refiner, seed=1))
    assert before > 0.25 and after < 0.1 and held_out < 0.1, (before, after, held_out)


def vectors(out_dir: Path) -> list:
    return json.loads((out_dir / "predictions.json").read_text())["frames"]
