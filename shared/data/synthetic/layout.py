"""Procedural intersection layouts: arms, lanes, markings and the world-frame vector map.

An intersection has 3 or 4 arms meeting at ``center``. Each arm is described in its own
(s, lateral) coordinates: s runs outward from the centre along ``direction``, lateral
runs along its left normal. Traffic keeps right, so inbound lanes sit at lateral > 0
and outbound lanes at lateral < 0, with the centre divider at lateral 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Polygon
from shapely.ops import unary_union

from shared.map_elements import MapClass, MapElement

SHOULDER_M = 0.5
CURB_RADIUS_M = 6.0
SIDEWALK_M = 3.0
STOP_LINE_WIDTH_M = 0.4
MARKING_WIDTH_M = 0.15


@dataclass(frozen=True)
class Stroke:
    """A painted line: world polyline (M, 2), width in metres, BGR colour, optional (on, off) dash."""

    points: np.ndarray
    width: float
    color: tuple[int, int, int]
    dash: tuple[float, float] | None = None


@dataclass(frozen=True)
class Fill:
    """A painted area: world polygon (M, 2) and BGR colour."""

    polygon: np.ndarray
    color: tuple[int, int, int]


@dataclass
class Arm:
    angle: float
    lanes_in: int
    lanes_out: int
    lane_width: float
    length: float
    crosswalk_width: float | None
    box_s: float = 0.0

    @property
    def direction(self) -> np.ndarray:
        return np.array([np.cos(self.angle), np.sin(self.angle)])

    @property
    def normal(self) -> np.ndarray:
        return np.array([-np.sin(self.angle), np.cos(self.angle)])

    @property
    def half_in(self) -> float:
        return self.lanes_in * self.lane_width + SHOULDER_M

    @property
    def half_out(self) -> float:
        return self.lanes_out * self.lane_width + SHOULDER_M

    @property
    def stop_s(self) -> float:
        return self.box_s + (self.crosswalk_width or 0.0) + 1.0

    def point(self, s: float | np.ndarray, lateral: float | np.ndarray) -> np.ndarray:
        """Arm coordinates -> offsets from the intersection centre, (..., 2)."""
        s, lateral = np.asarray(s, dtype=np.float64), np.asarray(lateral, dtype=np.float64)
        return s[..., None] * self.direction + lateral[..., None] * self.normal

    def inbound_center(self, lane: int) -> float:
        """Lateral offset of inbound lane ``lane`` (0 = next to the centre divider)."""
        return (lane + 0.5) * self.lane_width

    def outbound_center(self, lane: int) -> float:
        return -(lane + 0.5) * self.lane_width


@dataclass
class Intersection:
    id: str
    center: np.ndarray
    arms: list[Arm]
    elements: list[MapElement] = field(default_factory=list)
    surface: list[Fill] = field(default_factory=list)
    markings: list[Stroke | Fill] = field(default_factory=list)
    asphalt: tuple[int, int, int] = (80, 80, 80)

    @property
    def extent(self) -> float:
        """Half-size of the square that holds the whole layout, metres."""
        return max(a.length for a in self.arms) + SIDEWALK_M + 5.0


def sample_arm_angles(rng: np.random.Generator) -> list[float]:
    """3 or 4 arm directions, not all at right angles, at least 55 deg apart."""
    four_way = rng.random() < 0.6
    if four_way:
        base = np.radians([0.0, 90.0, 180.0, 270.0])
    elif rng.random() < 0.7:
        base = np.radians([0.0, 90.0, 270.0])
    else:
        base = np.radians([0.0, 120.0, 240.0])
    while True:
        angles = np.sort(base + rng.uniform(-np.radians(18), np.radians(18), len(base)))
        gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
        if gaps.min() > np.radians(55):
            return list((angles + rng.uniform(0, 2 * np.pi)) % (2 * np.pi))


def corner_s(a: Arm, b: Arm) -> float:
    """Distance along ``a`` where its inbound edge meets the outbound edge of ``b``
    (``b`` being the next arm counter-clockwise)."""
    # a.s * da + half_in_a * na == b.s * db - half_out_b * nb  ->  solve for (a.s, b.s)
    m = np.column_stack([a.direction, -b.direction])
    rhs = -a.half_in * a.normal - b.half_out * b.normal
    s_a, _ = np.linalg.solve(m, rhs)
    return float(s_a)


def corner_s_right(a: Arm, prev: Arm) -> float:
    """Distance along ``a`` where its outbound edge meets the inbound edge of the previous arm."""
    m = np.column_stack([a.direction, -prev.direction])
    rhs = a.half_out * a.normal + prev.half_in * prev.normal
    s_a, _ = np.linalg.solve(m, rhs)
    return float(s_a)


def make_intersection(iid: str, rng: np.random.Generator) -> Intersection:
    angles = sorted(sample_arm_angles(rng))
    lane_width = float(rng.uniform(3.0, 3.75))
    arms = []
    for angle in angles:
        lanes_in = int(rng.integers(1, 4))
        lanes_out = int(np.clip(lanes_in + rng.integers(-1, 2), 1, 3))
        crosswalk = float(rng.uniform(3.0, 5.0)) if rng.random() < 0.85 else None
        arms.append(Arm(angle, lanes_in, lanes_out, lane_width, float(rng.uniform(90.0, 110.0)), crosswalk))
    n = len(arms)
    for k, arm in enumerate(arms):
        left = corner_s(arm, arms[(k + 1) % n])
        right = corner_s_right(arm, arms[(k - 1) % n])
        arm.box_s = max(left, right, 4.0) + CURB_RADIUS_M * 0.5 + 1.0
    center = rng.uniform(-2000.0, 2000.0, size=2)
    inter = Intersection(
        iid, center, arms, asphalt=tuple(int(v) for v in rng.integers(60, 105) + rng.integers(-4, 5, 3))
    )
    inter.elements = vector_map(inter)
    inter.surface = road_surface(inter)
    inter.markings = paint_markings(inter, rng)
    return inter


def vector_map(inter: Intersection) -> list[MapElement]:
    """World-frame GT: stop lines, lane dividers (centre and lane separators), crossings."""
    c = inter.center
    out: list[MapElement] = []
    for arm in inter.arms:
        s0, s1 = arm.stop_s, arm.length
        out.append(
            MapElement(MapClass.STOP_LINE, c + arm.point([s0, s0], [0.0, arm.lanes_in * arm.lane_width]))
        )
        out.append(MapElement(MapClass.DIVIDER, c + arm.point([s0, s1], [0.0, 0.0])))
        for k in range(1, arm.lanes_in):
            out.append(MapElement(MapClass.DIVIDER, c + arm.point([s0, s1], [k * arm.lane_width] * 2)))
        for k in range(1, arm.lanes_out):
            out.append(MapElement(MapClass.DIVIDER, c + arm.point([s0, s1], [-k * arm.lane_width] * 2)))
        if arm.crosswalk_width:
            a, b = arm.box_s, arm.box_s + arm.crosswalk_width
            lat0, lat1 = -arm.half_out, arm.half_in
            ring = arm.point([a, b, b, a], [lat0, lat0, lat1, lat1])
            out.append(MapElement(MapClass.PED_CROSSING, c + ring))
    return out


def road_polygon(inter: Intersection) -> Polygon:
    """The drivable surface: arm strips joined at the centre, concave corners filleted like curbs."""
    strips = []
    for arm in inter.arms:
        ring = arm.point(
            [0.0, arm.length, arm.length, 0.0], [-arm.half_out, -arm.half_out, arm.half_in, arm.half_in]
        )
        strips.append(Polygon(inter.center + ring))
    road = unary_union(strips)
    return road.buffer(CURB_RADIUS_M, join_style="round").buffer(-CURB_RADIUS_M, join_style="round")


def road_surface(inter: Intersection) -> list[Fill]:
    road = road_polygon(inter)
    sidewalk = road.buffer(SIDEWALK_M, join_style="mitre")
    return [
        Fill(np.asarray(sidewalk.exterior.coords), (150, 155, 158)),
        Fill(np.asarray(road.buffer(0.25).exterior.coords), (185, 185, 185)),
        Fill(np.asarray(road.exterior.coords), inter.asphalt),
    ]


WHITE = (235, 235, 235)
YELLOW = (40, 200, 230)


def paint_markings(inter: Intersection, rng: np.random.Generator) -> list[Stroke | Fill]:
    """Painted lines in world coordinates: what the cameras see, not what the GT stores."""
    c = inter.center
    paint: list[Stroke | Fill] = []
    double_yellow = rng.random() < 0.5
    dash = (float(rng.uniform(2.0, 4.0)), float(rng.uniform(4.0, 8.0)))
    solid_run = float(rng.uniform(10.0, 30.0))
    for arm in inter.arms:
        s0, s1 = arm.stop_s, arm.length
        for off in [-0.18, 0.18] if double_yellow else [0.0]:
            paint.append(Stroke(c + arm.point([s0, s1], [off, off]), MARKING_WIDTH_M, YELLOW))
        separators = [k * arm.lane_width for k in range(1, arm.lanes_in)]
        separators += [-k * arm.lane_width for k in range(1, arm.lanes_out)]
        for lat in separators:
            paint.append(Stroke(c + arm.point([s0, s0 + solid_run], [lat, lat]), MARKING_WIDTH_M, WHITE))
            paint.append(
                Stroke(c + arm.point([s0 + solid_run, s1], [lat, lat]), MARKING_WIDTH_M, WHITE, dash)
            )
        stop = arm.point(
            [s0, s0, s0 + STOP_LINE_WIDTH_M, s0 + STOP_LINE_WIDTH_M],
            [0.0, arm.lanes_in * arm.lane_width, arm.lanes_in * arm.lane_width, 0.0],
        )
        paint.append(Fill(c + stop, WHITE))
        if arm.crosswalk_width:
            paint += zebra(inter, arm)
    return paint


def zebra(inter: Intersection, arm: Arm, stripe: float = 0.45, gap: float = 0.55) -> list[Fill]:
    """Zebra stripes running along the traffic direction, spread across the road."""
    a, b = arm.box_s, arm.box_s + (arm.crosswalk_width or 0.0)
    fills = []
    lat = -arm.half_out + 0.2
    while lat + stripe <= arm.half_in - 0.2:
        ring = arm.point([a, b, b, a], [lat, lat, lat + stripe, lat + stripe])
        fills.append(Fill(inter.center + ring, WHITE))
        lat += stripe + gap
    return fills
