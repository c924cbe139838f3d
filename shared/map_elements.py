"""Vector map elements: classes, arc-length resampling, clipping and permutation groups.

Following the paper (after MapTRv2), pedestrian crossings are closed polygons and
lane dividers and stop lines are open polylines. A closed polygon is stored as its
distinct vertices (the closing edge from the last vertex back to the first is
implicit); an open polyline as its vertices in order.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from shapely.geometry import LineString, Polygon, box

from shared.geometry import Pose


class MapClass(StrEnum):
    PED_CROSSING = "ped_crossing"
    DIVIDER = "divider"
    STOP_LINE = "stop_line"

    @property
    def closed(self) -> bool:
        return self is MapClass.PED_CROSSING

    @property
    def index(self) -> int:
        return CLASSES.index(self)


CLASSES: tuple[MapClass, ...] = (MapClass.PED_CROSSING, MapClass.DIVIDER, MapClass.STOP_LINE)


@dataclass(frozen=True)
class MapElement:
    """cls: class; points: (M, 2|3) vertices in the frame named by whoever holds it."""

    cls: MapClass
    points: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "cls", MapClass(self.cls))
        object.__setattr__(self, "points", np.asarray(self.points, dtype=np.float64))

    @property
    def closed(self) -> bool:
        return self.cls.closed

    def resampled(self, n: int) -> np.ndarray:
        return resample(self.points[:, :2], n, self.closed)

    def to_dict(self) -> dict:
        return {"cls": self.cls.value, "pts": np.round(self.points[:, :2], 4).tolist()}


def transform_elements(elements: list[MapElement], target_from_source: Pose) -> list[MapElement]:
    """Move planar elements between frames (e.g. world -> ego with ego_pose.inverse())."""
    return [MapElement(e.cls, target_from_source.transform_points(e.points[:, :2])) for e in elements]


def drop_closing_vertex(points: np.ndarray) -> np.ndarray:
    """A ring given with its first vertex repeated at the end -> distinct vertices."""
    if len(points) > 1 and closes(points):
        return points[:-1]
    return points


def resample(points: np.ndarray, n: int, closed: bool) -> np.ndarray:
    """(M, 2) -> (n, 2) points evenly spaced by arc length.

    Open polylines keep both end points. Closed rings are walked once around
    (closing edge included) and return n distinct points starting at vertex 0.
    """
    pts = np.asarray(points, dtype=np.float64)
    if closed:
        pts = drop_closing_vertex(pts)
        pts = np.concatenate([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    total = arc[-1]
    if total <= 0:
        return np.repeat(pts[:1], n, axis=0)
    if closed:
        targets = np.linspace(0.0, total, n, endpoint=False)
    else:
        targets = np.linspace(0.0, total, n)
    x = np.interp(targets, arc, pts[:, 0])
    y = np.interp(targets, arc, pts[:, 1])
    return np.stack([x, y], axis=1)


def closes(ring: np.ndarray) -> bool:
    """Whether a ring's last vertex repeats its first (``np.allclose``'s test, written out: this
    runs for every ring of every frame, and allclose's generality costs several times as much)."""
    first, last = ring[0, :2], ring[-1, :2]
    return bool(np.all(np.abs(first - last) <= 1e-8 + 1e-5 * np.abs(last)))


def resample_many(points: list[np.ndarray], n: int, closed: list[bool]) -> np.ndarray:
    """E elements' (M, 2) points -> (E, n, 2), each as ``resample`` gives it (to float rounding):
    one array operation for the elements that share a vertex count and neither is a ring given
    with its closing vertex, ``resample`` for the others."""
    out = np.zeros((len(points), n, 2))
    groups: dict[tuple[int, bool], list[int]] = {}
    for i, (pts, ring) in enumerate(zip(points, closed, strict=True)):
        pts = np.asarray(pts, dtype=np.float64)
        if len(pts) < 2 or (ring and closes(pts)):
            out[i] = resample(pts[:, :2], n, ring)
        else:
            groups.setdefault((len(pts), bool(ring)), []).append(i)
    for (_, ring), rows in groups.items():
        pts = np.stack([np.asarray(points[i], dtype=np.float64)[:, :2] for i in rows])  # (G, M, 2)
        out[rows] = resample_stacked(pts, n, ring)
    return out


def resample_stacked(pts: np.ndarray, n: int, closed: bool) -> np.ndarray:
    """(G, M, 2) polylines of one vertex count (rings without their closing vertex) -> (G, n, 2)
    evenly spaced by arc length, as ``resample``."""
    if closed:
        pts = np.concatenate([pts, pts[:, :1]], axis=1)
    lengths = np.linalg.norm(np.diff(pts, axis=1), axis=2)  # (G, M - 1)
    arc = np.concatenate([np.zeros((len(pts), 1)), np.cumsum(lengths, axis=1)], axis=1)
    total = arc[:, -1:]  # (G, 1)
    targets = np.linspace(0.0, 1.0, n, endpoint=not closed)[None] * total  # (G, n)
    # the segment each target lies on: the last vertex at or before it (the final one ends the line)
    seg = np.clip((arc[:, None, :] <= targets[:, :, None]).sum(-1) - 1, 0, pts.shape[1] - 2)  # (G, n)
    start, end = np.take_along_axis(arc, seg, 1), np.take_along_axis(arc, seg + 1, 1)
    t = np.clip((targets - start) / np.maximum(end - start, 1e-300), 0.0, 1.0)[..., None]
    a = np.take_along_axis(pts, seg[..., None], 1)
    b = np.take_along_axis(pts, seg[..., None] + 1, 1)
    out = a + t * (b - a)
    return np.where(total[..., None] > 0, out, pts[:, :1])


def permutations(points: np.ndarray, closed: bool) -> np.ndarray:
    """(Nv, 2) -> (P, Nv, 2): the element's equivalent orderings (the paper's Gamma).

    Open polyline: P = 2 (as given, reversed). Closed polygon: P = 2 * Nv (every
    starting vertex, each in both directions), ordered gamma^0, gamma^1, ... as in the
    paper: gamma^{2k}(j) = (j + k) % Nv, gamma^{2k+1}(j) = (Nv - 1) - (j + k) % Nv.
    """
    return points[permutation_indices(len(points), closed)]


def permutation_indices(nv: int, closed: bool) -> np.ndarray:
    """(P, Nv) integer index arrays of the permutation group (see ``permutations``)."""
    j = np.arange(nv)
    if not closed:
        return np.stack([j, nv - 1 - j])
    rows = []
    for k in range(nv):
        shifted = (j + k) % nv
        rows.append(shifted)
        rows.append(nv - 1 - shifted)
    return np.stack(rows)


def clip_element(
    element: MapElement, x_range: tuple[float, float], y_range: tuple[float, float]
) -> list[MapElement]:
    """Clip to an axis-aligned box; a polyline may split into several pieces.

    A polygon keeps the exterior of its intersection with the box (a crossing cut
    by the range edge stays a closed polygon along that edge, as MapTR's GT does).
    """
    window = box(x_range[0], y_range[0], x_range[1], y_range[1])
    pts = element.points[:, :2]
    if element.closed:
        ring = drop_closing_vertex(pts)
        if len(ring) < 3:
            return []
        clipped = Polygon(ring).buffer(0).intersection(window)
        return [
            MapElement(element.cls, np.asarray(poly.exterior.coords)[:-1])
            for poly in _polygons(clipped)
            if poly.area > 1e-6
        ]
    if len(pts) < 2:
        return []
    clipped = LineString(pts).intersection(window)
    return [
        MapElement(element.cls, np.asarray(line.coords)) for line in _lines(clipped) if line.length > 1e-6
    ]


def clip_elements(
    elements: list[MapElement], x_range: tuple[float, float], y_range: tuple[float, float]
) -> list[MapElement]:
    return [piece for element in elements for piece in clip_element(element, x_range, y_range)]


def _polygons(geom) -> list[Polygon]:
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    return [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon)]


def _lines(geom) -> list[LineString]:
    """LineStrings of a clip result; touching points in a GeometryCollection are dropped."""
    if geom.is_empty:
        return []
    if isinstance(geom, LineString):
        return [geom]
    return [line for g in getattr(geom, "geoms", []) for line in _lines(g) if isinstance(line, LineString)]
