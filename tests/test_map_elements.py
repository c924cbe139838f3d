"""Tests for shared.map_elements: resampling, permutation groups and clipping."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import Point, Polygon

from shared.map_elements import (
    CLASSES,
    MapClass,
    MapElement,
    clip_element,
    clip_elements,
    drop_closing_vertex,
    permutation_indices,
    permutations,
    resample,
)

X_RANGE = (-5.0, 5.0)
Y_RANGE = (-3.0, 3.0)


def signed_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def inside_box(pts: np.ndarray, x_range=X_RANGE, y_range=Y_RANGE, eps=1e-9) -> bool:
    return bool(
        np.all(pts[:, 0] >= x_range[0] - eps)
        and np.all(pts[:, 0] <= x_range[1] + eps)
        and np.all(pts[:, 1] >= y_range[0] - eps)
        and np.all(pts[:, 1] <= y_range[1] + eps)
    )


# --------------------------------------------------------------------------- classes


def test_classes():
    assert CLASSES == (MapClass.PED_CROSSING, MapClass.DIVIDER, MapClass.STOP_LINE)
    assert [c.index for c in CLASSES] == [0, 1, 2]
    assert MapClass.PED_CROSSING.closed
    assert not MapClass.DIVIDER.closed and not MapClass.STOP_LINE.closed


def test_map_element_coerces_class_and_points():
    el = MapElement("divider", [[0, 0], [1, 2]])
    assert el.cls is MapClass.DIVIDER
    assert el.points.dtype == np.float64
    assert not el.closed
    assert MapElement("ped_crossing", np.zeros((3, 2))).closed
    with pytest.raises(ValueError):
        MapElement("not_a_class", np.zeros((2, 2)))


def test_map_element_to_dict_drops_z_and_rounds():
    el = MapElement(MapClass.STOP_LINE, [[1.123456, 2.0, 9.0], [3.0, 4.987654, 9.0]])
    assert el.to_dict() == {"cls": "stop_line", "pts": [[1.1235, 2.0], [3.0, 4.9877]]}


def test_drop_closing_vertex():
    ring = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    np.testing.assert_array_equal(drop_closing_vertex(ring), ring[:3])
    np.testing.assert_array_equal(drop_closing_vertex(ring[:3]), ring[:3])


# --------------------------------------------------------------------------- resample


def test_resample_open_hand_values():
    pts = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    out = resample(pts, 5, closed=False)
    np.testing.assert_allclose(out, [[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.0, 1.0], [2.0, 2.0]], atol=1e-12)


def test_resample_open_keeps_endpoints_and_equal_spacing():
    rng = np.random.default_rng(0)
    pts = np.cumsum(rng.normal(size=(8, 2)), axis=0)
    for n in (2, 3, 20, 50):
        out = resample(pts, n, closed=False)
        assert out.shape == (n, 2)
        np.testing.assert_allclose(out[0], pts[0], atol=1e-12)
        np.testing.assert_allclose(out[-1], pts[-1], atol=1e-12)
    # On a straight polyline (arc length == chord), the spacing is exactly total / (n - 1).
    line = np.array([[0.0, 0.0], [1.0, 1.0], [3.0, 3.0], [6.0, 6.0]])
    out = resample(line, 7, closed=False)
    gaps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    np.testing.assert_allclose(gaps, np.full(6, 6.0 * np.sqrt(2.0) / 6.0), atol=1e-12)


def test_resample_open_spacing_is_by_arc_length():
    # Unequal vertex spacing must not leak into the output: the long segment gets more points.
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0]])
    out = resample(pts, 11, closed=False)
    np.testing.assert_allclose(out[:, 0], np.arange(11.0), atol=1e-12)
    np.testing.assert_allclose(out[:, 1], 0.0)


def test_resample_closed_walks_closing_edge():
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    out = resample(square, 8, closed=True)
    np.testing.assert_allclose(
        out,
        [[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [1.0, 0.5], [1.0, 1.0], [0.5, 1.0], [0.0, 1.0], [0.0, 0.5]],
        atol=1e-12,
    )
    # n distinct points, equally spaced around the ring including last -> first.
    assert len(np.unique(np.round(out, 9), axis=0)) == 8
    gaps = np.linalg.norm(np.diff(np.concatenate([out, out[:1]]), axis=0), axis=1)
    np.testing.assert_allclose(gaps, 0.5, atol=1e-12)


def test_resample_closed_non_vertex_samples():
    rect = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 1.0], [0.0, 1.0]])  # perimeter 8
    out = resample(rect, 4, closed=True)
    np.testing.assert_allclose(out, [[0.0, 0.0], [2.0, 0.0], [3.0, 1.0], [1.0, 1.0]], atol=1e-12)


def test_resample_closed_ignores_repeated_closing_vertex():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    a = resample(square, 10, closed=True)
    b = resample(np.concatenate([square, square[:1]]), 10, closed=True)
    np.testing.assert_allclose(a, b, atol=1e-12)
    assert not np.allclose(a[0], a[-1])


def test_resample_closed_generic_ring_spacing():
    rng = np.random.default_rng(1)
    ang = np.sort(rng.uniform(0, 2 * np.pi, 9))
    ring = np.column_stack([np.cos(ang), np.sin(ang)]) * rng.uniform(1, 3, (9, 1))
    out = resample(ring, 40, closed=True)
    assert out.shape == (40, 2)
    np.testing.assert_allclose(out[0], ring[0], atol=1e-12)
    assert len(np.unique(np.round(out, 9), axis=0)) == 40
    # Every output point lies on the ring: its distance along the boundary advances by perimeter / n.
    closed = np.concatenate([ring, ring[:1]])
    perim = np.linalg.norm(np.diff(closed, axis=0), axis=1).sum()
    poly = Polygon(ring)
    dists = [poly.exterior.project(Point(p)) for p in out]
    np.testing.assert_allclose(np.diff(dists), perim / 40, atol=1e-9)


def test_resample_degenerate_repeats_point():
    out = resample(np.array([[2.0, 3.0], [2.0, 3.0]]), 4, closed=False)
    np.testing.assert_array_equal(out, np.tile([2.0, 3.0], (4, 1)))


def test_map_element_resampled_uses_class_closure_and_xy():
    square3d = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0], [1.0, 1.0, 5.0], [0.0, 1.0, 5.0]])
    ped = MapElement(MapClass.PED_CROSSING, square3d).resampled(4)
    div = MapElement(MapClass.DIVIDER, square3d).resampled(4)
    assert ped.shape == div.shape == (4, 2)
    np.testing.assert_allclose(ped, square3d[:, :2], atol=1e-12)  # perimeter 4, one per vertex
    np.testing.assert_allclose(div[-1], [0.0, 1.0])  # open: ends at the last vertex


# --------------------------------------------------------------------------- permutations


def test_polyline_permutations():
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 1.0], [4.0, 4.0]])
    perms = permutations(pts, closed=False)
    assert perms.shape == (2, 4, 2)
    np.testing.assert_array_equal(perms[0], pts)
    np.testing.assert_array_equal(perms[1], pts[::-1])
    np.testing.assert_array_equal(permutation_indices(4, False), [[0, 1, 2, 3], [3, 2, 1, 0]])


@pytest.mark.parametrize("nv", [3, 4, 5, 20])
def test_polygon_permutation_indices_match_paper(nv):
    idx = permutation_indices(nv, closed=True)
    assert idx.shape == (2 * nv, nv)
    j = np.arange(nv)
    for k in range(nv):
        np.testing.assert_array_equal(idx[2 * k], (j + k) % nv)
        np.testing.assert_array_equal(idx[2 * k + 1], (nv - 1) - (j + k) % nv)
    # Each row is a permutation of 0..nv-1 and all 2 * nv rows are distinct.
    assert all(sorted(row) == list(range(nv)) for row in idx.tolist())
    assert len({tuple(row) for row in idx.tolist()}) == 2 * nv


def test_polygon_permutation_indices_hand_values():
    idx = permutation_indices(4, closed=True)
    np.testing.assert_array_equal(
        idx,
        [
            [0, 1, 2, 3],  # gamma^0
            [3, 2, 1, 0],  # gamma^1
            [1, 2, 3, 0],  # gamma^2
            [2, 1, 0, 3],  # gamma^3
            [2, 3, 0, 1],
            [1, 0, 3, 2],
            [3, 0, 1, 2],
            [0, 3, 2, 1],
        ],
    )


def test_polygon_permutations_generic_polygon():
    rng = np.random.default_rng(2)
    nv = 6
    ang = np.sort(rng.uniform(0, 2 * np.pi, nv))
    poly = np.column_stack([np.cos(ang), np.sin(ang)]) * rng.uniform(1, 2, (nv, 1))
    perms = permutations(poly, closed=True)
    assert perms.shape == (2 * nv, nv, 2)
    # All orderings are distinct point sequences of the same vertex set.
    assert len({p.round(12).tobytes() for p in perms}) == 2 * nv
    for p in perms:
        assert {tuple(v) for v in p.round(12)} == {tuple(v) for v in poly.round(12)}
    # Even orderings keep the orientation (same signed area), odd ones reverse it.
    area = signed_area(poly)
    for i, p in enumerate(perms):
        assert signed_area(p) == pytest.approx(area if i % 2 == 0 else -area)
    # Every ordering describes the same closed ring: consecutive vertices are polygon neighbours.
    edges = {frozenset((tuple(poly[i]), tuple(poly[(i + 1) % nv]))) for i in range(nv)}
    for p in perms:
        assert {frozenset((tuple(p[i]), tuple(p[(i + 1) % nv]))) for i in range(nv)} == edges


# --------------------------------------------------------------------------- clipping


def test_clip_polyline_inside_unchanged():
    pts = np.array([[-1.0, 0.0], [0.0, 1.0], [2.0, -1.0]])
    out = clip_element(MapElement(MapClass.DIVIDER, pts), X_RANGE, Y_RANGE)
    assert len(out) == 1
    np.testing.assert_allclose(out[0].points, pts)
    assert out[0].cls is MapClass.DIVIDER


def test_clip_polyline_crossing_is_cut_at_edge():
    out = clip_element(MapElement(MapClass.DIVIDER, [[0.0, 0.0], [10.0, 2.0]]), X_RANGE, Y_RANGE)
    assert len(out) == 1
    pts = out[0].points
    assert inside_box(pts)
    assert {tuple(np.round(p, 9)) for p in pts} == {(0.0, 0.0), (5.0, 1.0)}


def test_clip_polyline_through_both_sides():
    out = clip_element(MapElement(MapClass.STOP_LINE, [[-10.0, 1.0], [10.0, 1.0]]), X_RANGE, Y_RANGE)
    assert len(out) == 1
    assert out[0].cls is MapClass.STOP_LINE
    assert {tuple(np.round(p, 9)) for p in out[0].points} == {(-5.0, 1.0), (5.0, 1.0)}


def test_clip_polyline_leaving_and_reentering_splits_in_two():
    # Goes out through x = 5, runs outside, and comes back in at y = 2.
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 2.0], [0.0, 2.0]])
    out = clip_element(MapElement(MapClass.DIVIDER, pts), X_RANGE, Y_RANGE)
    assert len(out) == 2
    for piece in out:
        assert inside_box(piece.points)
        assert len(piece.points) == 2
        assert piece.cls is MapClass.DIVIDER
    got = sorted(tuple(sorted(tuple(np.round(p, 9)) for p in piece.points)) for piece in out)
    assert got == [((0.0, 0.0), (5.0, 0.0)), ((0.0, 2.0), (5.0, 2.0))]
    total = sum(np.linalg.norm(np.diff(piece.points, axis=0), axis=1).sum() for piece in out)
    assert total == pytest.approx(10.0)


def test_clip_polyline_with_z_uses_xy():
    out = clip_element(MapElement(MapClass.DIVIDER, [[0.0, 0.0, 3.0], [10.0, 0.0, 3.0]]), X_RANGE, Y_RANGE)
    assert len(out) == 1
    assert out[0].points.shape[1] == 2
    assert inside_box(out[0].points)


def test_clip_polyline_fully_outside_is_empty():
    el = MapElement(MapClass.DIVIDER, [[6.0, 0.0], [9.0, 5.0], [20.0, 1.0]])
    assert clip_element(el, X_RANGE, Y_RANGE) == []


def test_clip_polyline_touching_corner_is_dropped():
    # Passes through the corner (5, 3) only: a point intersection, no line left.
    el = MapElement(MapClass.DIVIDER, [[4.0, 4.0], [6.0, 2.0]])
    assert clip_element(el, X_RANGE, Y_RANGE) == []


def test_clip_polyline_touch_point_outside_piece_is_dropped():
    # Exits through x = 5, then a vertex outside touches the edge at (5, 2) only: the clip is
    # a line plus a point, and only the line survives.
    pts = np.array([[0.0, -1.0], [8.0, -1.0], [8.0, 2.0], [5.0, 2.0], [8.0, 2.5]])
    out = clip_element(MapElement(MapClass.DIVIDER, pts), X_RANGE, Y_RANGE)
    assert len(out) == 1
    assert {tuple(np.round(p, 9)) for p in out[0].points} == {(0.0, -1.0), (5.0, -1.0)}


def test_clip_polyline_single_point_is_empty():
    assert clip_element(MapElement(MapClass.DIVIDER, [[0.0, 0.0]]), X_RANGE, Y_RANGE) == []


def test_clip_polygon_inside_unchanged():
    square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    out = clip_element(MapElement(MapClass.PED_CROSSING, square), X_RANGE, Y_RANGE)
    assert len(out) == 1
    assert Polygon(out[0].points).equals(Polygon(square))
    assert len(out[0].points) == 4


def test_clip_polygon_crossing_edge_stays_closed_inside():
    square = np.array([[3.0, -1.0], [7.0, -1.0], [7.0, 1.0], [3.0, 1.0]])
    out = clip_element(MapElement(MapClass.PED_CROSSING, square), X_RANGE, Y_RANGE)
    assert len(out) == 1
    piece = out[0]
    assert piece.cls is MapClass.PED_CROSSING and piece.closed
    pts = piece.points
    assert inside_box(pts)
    # Stored as distinct vertices: the closing vertex is not repeated.
    assert not np.allclose(pts[0], pts[-1])
    assert len(pts) == 4
    assert Polygon(pts).is_valid
    assert abs(signed_area(pts)) == pytest.approx(4.0)
    assert Polygon(pts).equals(Polygon([[3.0, -1.0], [5.0, -1.0], [5.0, 1.0], [3.0, 1.0]]))
    # The cut edge runs along x = 5.
    assert np.sum(np.isclose(pts[:, 0], 5.0)) == 2


def test_clip_polygon_with_repeated_closing_vertex():
    ring = np.array([[3.0, -1.0], [7.0, -1.0], [7.0, 1.0], [3.0, 1.0], [3.0, -1.0]])
    out = clip_element(MapElement(MapClass.PED_CROSSING, ring), X_RANGE, Y_RANGE)
    assert len(out) == 1
    assert abs(signed_area(out[0].points)) == pytest.approx(4.0)


def test_clip_polygon_sliver_and_edge_contact_are_dropped():
    # Overlapping the box by 1e-9 m leaves a sliver of ~2e-9 m^2, below the area threshold.
    sliver = np.array([[5.0 - 1e-9, -1.0], [7.0, -1.0], [7.0, 1.0], [5.0 - 1e-9, 1.0]])
    assert clip_element(MapElement(MapClass.PED_CROSSING, sliver), X_RANGE, Y_RANGE) == []
    # Sharing only the edge x = 5 gives a line, not a polygon.
    touching = np.array([[5.0, -1.0], [7.0, -1.0], [7.0, 1.0], [5.0, 1.0]])
    assert clip_element(MapElement(MapClass.PED_CROSSING, touching), X_RANGE, Y_RANGE) == []


def test_clip_polygon_split_into_two():
    # A U shape whose bottom lies outside (y < -3): the clip leaves the two arms.
    outer = [[-4.0, -5.0], [4.0, -5.0], [4.0, 2.0], [2.0, 2.0]]
    inner = [[2.0, -4.0], [-2.0, -4.0], [-2.0, 2.0], [-4.0, 2.0]]
    u_shape = np.array(outer + inner)
    out = clip_element(MapElement(MapClass.PED_CROSSING, u_shape), X_RANGE, Y_RANGE)
    assert len(out) == 2
    for piece in out:
        assert inside_box(piece.points)
        assert abs(signed_area(piece.points)) == pytest.approx(2.0 * 5.0)


def test_clip_polygon_fully_outside_is_empty():
    square = np.array([[6.0, 0.0], [8.0, 0.0], [8.0, 2.0], [6.0, 2.0]])
    assert clip_element(MapElement(MapClass.PED_CROSSING, square), X_RANGE, Y_RANGE) == []


def test_clip_polygon_too_few_vertices_is_empty():
    assert clip_element(MapElement(MapClass.PED_CROSSING, [[0.0, 0.0], [1.0, 1.0]]), X_RANGE, Y_RANGE) == []


def test_clip_polygon_containing_whole_box_becomes_the_box():
    big = np.array([[-50.0, -50.0], [50.0, -50.0], [50.0, 50.0], [-50.0, 50.0]])
    out = clip_element(MapElement(MapClass.PED_CROSSING, big), X_RANGE, Y_RANGE)
    assert len(out) == 1
    assert abs(signed_area(out[0].points)) == pytest.approx(10.0 * 6.0)


def test_clip_elements_flattens():
    elements = [
        MapElement(MapClass.DIVIDER, [[0.0, 0.0], [10.0, 0.0], [10.0, 2.0], [0.0, 2.0]]),  # 2 pieces
        MapElement(MapClass.PED_CROSSING, [[3.0, -1.0], [7.0, -1.0], [7.0, 1.0], [3.0, 1.0]]),  # 1 piece
        MapElement(MapClass.STOP_LINE, [[20.0, 0.0], [30.0, 0.0]]),  # gone
    ]
    out = clip_elements(elements, X_RANGE, Y_RANGE)
    assert [el.cls for el in out] == [MapClass.DIVIDER, MapClass.DIVIDER, MapClass.PED_CROSSING]
