"""Vehicles and their routes through an intersection (10 Hz, 5-15 m/s, straight and turns)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.data.synthetic.layout import Intersection
from shared.geometry import Pose

APPROACH_M = 70.0  # how far before the stop line a route starts


@dataclass(frozen=True)
class Route:
    """A drivable centreline (M, 2) in world coordinates with its cumulative arc length."""

    points: np.ndarray

    @property
    def arc(self) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0), axis=1))])

    @property
    def length(self) -> float:
        return float(self.arc[-1])

    def pose_at(self, s: float) -> Pose:
        """Ground pose (x forward along the route) at arc length s (clamped to the route)."""
        arc = self.arc
        s = float(np.clip(s, 0.0, arc[-1]))
        x = np.interp(s, arc, self.points[:, 0])
        y = np.interp(s, arc, self.points[:, 1])
        i = int(np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(arc) - 2))
        d = self.points[i + 1] - self.points[i]
        return Pose.planar(float(x), float(y), float(np.arctan2(d[1], d[0])))


@dataclass(frozen=True)
class Vehicle:
    """A box-shaped road user moving along ``route`` at constant ``speed`` from arc length ``s0``.

    size: (length, width, height) in metres; the pose origin is the footprint centre.
    """

    route: Route
    s0: float
    speed: float
    size: tuple[float, float, float]
    color: tuple[int, int, int]
    kind: str

    def pose_at(self, t: float) -> Pose:
        return self.route.pose_at(self.s0 + self.speed * t)


KINDS = {
    "car": ((4.2, 4.9), (1.7, 1.9), (1.4, 1.6)),
    "suv": ((4.6, 5.1), (1.85, 2.0), (1.65, 1.9)),
    "truck": ((7.0, 11.0), (2.4, 2.55), (3.0, 3.8)),
    "bus": ((10.0, 12.0), (2.45, 2.55), (3.0, 3.3)),
}


def sample_size(kind: str, rng: np.random.Generator) -> tuple[float, float, float]:
    return tuple(float(rng.uniform(*r)) for r in KINDS[kind])  # type: ignore[return-value]


def sample_color(rng: np.random.Generator) -> tuple[int, int, int]:
    palette = [
        (30, 30, 30),
        (230, 230, 230),
        (160, 160, 165),
        (40, 40, 170),
        (150, 80, 30),
        (40, 110, 50),
        (30, 160, 210),
        (90, 60, 40),
    ]
    base = np.array(palette[int(rng.integers(len(palette)))]) + rng.integers(-15, 16, 3)
    return tuple(int(v) for v in np.clip(base, 0, 255))  # type: ignore[return-value]


def bezier(p0: np.ndarray, h0: np.ndarray, p1: np.ndarray, h1: np.ndarray, n: int = 24) -> np.ndarray:
    """Cubic Bezier from p0 leaving along h0 to p1 arriving along h1, (n, 2)."""
    reach = 0.45 * np.linalg.norm(p1 - p0)
    c0, c1 = p0 + h0 * reach, p1 - h1 * reach
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def make_route(inter: Intersection, arm_in: int, arm_out: int, rng: np.random.Generator) -> Route:
    """Inbound along arm_in, through the junction, outbound along arm_out, keeping to the lane
    a driver would take (curb lane for right turns, centre lane for left turns)."""
    a, b = inter.arms[arm_in], inter.arms[arm_out]
    n = len(inter.arms)
    if arm_out == (arm_in + 1) % n:  # next arm counter-clockwise: a right turn
        lane_in, lane_out = a.lanes_in - 1, b.lanes_out - 1
    elif arm_out == (arm_in - 1) % n:  # left turn
        lane_in, lane_out = 0, 0
    else:
        lane_in = int(rng.integers(a.lanes_in))
        lane_out = min(lane_in, b.lanes_out - 1)
    c = inter.center
    lat_in, lat_out = a.inbound_center(lane_in), b.outbound_center(lane_out)
    approach = c + a.point(np.linspace(a.stop_s + APPROACH_M, a.stop_s, 15), np.full(15, lat_in))
    exit_ = c + b.point(np.linspace(b.box_s, b.length - 5.0, 15), np.full(15, lat_out))
    turn = bezier(approach[-1], -a.direction, exit_[0], b.direction)
    return Route(np.concatenate([approach, turn[1:-1], exit_]))


def random_route(inter: Intersection, rng: np.random.Generator, arm_in: int | None = None) -> Route:
    n = len(inter.arms)
    arm_in = int(rng.integers(n)) if arm_in is None else arm_in
    arm_out = int((arm_in + rng.integers(1, n)) % n)
    return make_route(inter, arm_in, arm_out, rng)


def make_ego(
    inter: Intersection, rng: np.random.Generator, start_m: tuple[float, float] = (10.0, 45.0)
) -> Vehicle:
    """The ego car starts ``start_m`` (min, max) metres before the stop line, 5-15 m/s."""
    route = random_route(inter, rng)
    s0 = APPROACH_M - float(rng.uniform(*start_m))
    return Vehicle(route, s0, float(rng.uniform(5.0, 15.0)), (4.7, 1.85, 1.5), (200, 200, 200), "car")


def make_traffic(
    inter: Intersection, ego: Vehicle, count: int, lead_truck: bool, rng: np.random.Generator
) -> list[Vehicle]:
    """Other road users: an optional truck ahead of the ego (the occluder the paper is about),
    queues waiting at stop lines, and vehicles crossing on other routes."""
    out: list[Vehicle] = []
    if lead_truck:
        size = sample_size("truck", rng)
        gap = float(rng.uniform(8.0, 16.0)) + size[0] / 2 + ego.size[0] / 2
        out.append(Vehicle(ego.route, ego.s0 + gap, ego.speed, size, sample_color(rng), "truck"))
    for _ in range(count):
        kind = str(rng.choice(["car", "car", "suv", "truck", "bus"], p=[0.4, 0.2, 0.2, 0.12, 0.08]))
        size = sample_size(kind, rng)
        route = random_route(inter, rng)
        if rng.random() < 0.4:  # waiting at a stop line
            s0 = APPROACH_M - size[0] / 2 - 1.0 - float(rng.uniform(0.0, 12.0))
            out.append(Vehicle(route, s0, 0.0, size, sample_color(rng), kind))
        else:
            s0 = float(rng.uniform(0.0, route.length * 0.8))
            out.append(Vehicle(route, s0, float(rng.uniform(5.0, 15.0)), size, sample_color(rng), kind))
    return out
