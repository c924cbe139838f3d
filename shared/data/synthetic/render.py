"""OpenCV rendering of a camera view: textured ground, vehicles as solid occluding boxes,
sky, haze, lighting, noise and blur.

The ground is painted once per intersection into a top-down texture; each view warps
it with the camera's ground homography (exact for the z = 0 plane). Vehicles are drawn
afterwards, far to near, so they hide the markings behind them as real traffic does.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from shared.data.synthetic.layout import Fill, Intersection, Stroke
from shared.data.synthetic.traffic import Vehicle
from shared.geometry import PinholeCamera, Pose

SUN = np.array([0.4, 0.3, 0.87]) / np.linalg.norm([0.4, 0.3, 0.87])


@dataclass(frozen=True)
class Look:
    """Photometric conditions of one sequence (time of day, weather, sensor)."""

    gain: float
    gamma: float
    tint: tuple[float, float, float]
    sky_top: tuple[int, int, int]
    sky_horizon: tuple[int, int, int]
    haze_m: float
    noise_sigma: float
    blur_sigma: float


def sample_look(rng: np.random.Generator) -> Look:
    dusk = rng.random() < 0.2
    sky_top = (int(rng.uniform(150, 220)), int(rng.uniform(110, 160)), int(rng.uniform(60, 110)))
    return Look(
        gain=float(rng.uniform(0.45, 0.7) if dusk else rng.uniform(0.8, 1.25)),
        gamma=float(rng.uniform(0.85, 1.2)),
        tint=tuple(float(v) for v in rng.uniform(0.9, 1.1, 3)),  # type: ignore[arg-type]
        sky_top=sky_top,
        sky_horizon=(int(rng.uniform(200, 240)),) * 3,  # type: ignore[arg-type]
        haze_m=float(rng.uniform(150.0, 600.0)),
        noise_sigma=float(rng.uniform(1.0, 6.0)),
        blur_sigma=float(rng.uniform(0.0, 1.2)),
    )


class GroundTexture:
    """A top-down image of an intersection's ground, ``m_per_px`` metres per pixel."""

    def __init__(self, inter: Intersection, m_per_px: float, rng: np.random.Generator) -> None:
        self.m_per_px = m_per_px
        extent = inter.extent
        self.origin = inter.center + np.array([-extent, extent])  # world (x, y) of the top-left corner
        size = int(np.ceil(2 * extent / m_per_px))
        # texture pixel (u, v) from world (x, y): u grows with x, v grows with -y
        self.texture_from_world = np.array(
            [
                [1 / m_per_px, 0.0, -self.origin[0] / m_per_px - 0.5],
                [0.0, -1 / m_per_px, self.origin[1] / m_per_px - 0.5],
                [0.0, 0.0, 1.0],
            ]
        )
        grass, dirt = np.array([60, 115, 80]), np.array([85, 115, 135])  # BGR
        mix = float(rng.random())
        self.off_road = tuple(int(v) for v in (grass * (1 - mix) + dirt * mix) * rng.uniform(0.8, 1.15))
        self.image = self._paint(inter, size, rng)
        self.coarse = cv2.GaussianBlur(self.image, (0, 0), 3.0)

    def _to_px(self, pts: np.ndarray) -> np.ndarray:
        homog = np.column_stack([pts[:, :2], np.ones(len(pts))]) @ self.texture_from_world.T
        return np.round(homog[:, :2] * 4).astype(np.int32)  # 2 bits of sub-pixel precision

    def _paint(self, inter: Intersection, size: int, rng: np.random.Generator) -> np.ndarray:
        lowfreq = cv2.resize(rng.normal(0, 12, (24, 24, 1)).astype(np.float32), (size, size))
        img = np.clip(np.array(self.off_road, np.float32) + lowfreq[..., None], 0, 255).astype(np.uint8)
        for fill in inter.surface:
            cv2.fillPoly(img, [self._to_px(fill.polygon)], fill.color, cv2.LINE_AA, shift=2)
        grain = rng.normal(0, 5, (size // 2, size // 2)).astype(np.float32)
        img = np.clip(img + cv2.resize(grain, (size, size))[..., None], 0, 255).astype(np.uint8)
        paint = img.copy()
        for mark in inter.markings:
            self._draw(paint, mark)
        wear = float(rng.uniform(0.7, 1.0))
        return cv2.addWeighted(paint, wear, img, 1 - wear, 0)

    def _draw(self, img: np.ndarray, mark: Stroke | Fill) -> None:
        if isinstance(mark, Fill):
            cv2.fillPoly(img, [self._to_px(mark.polygon)], mark.color, cv2.LINE_AA, shift=2)
            return
        thickness = max(1, int(round(mark.width / self.m_per_px)))
        for piece in dashes(mark.points, mark.dash):
            cv2.polylines(img, [self._to_px(piece)], False, mark.color, thickness, cv2.LINE_AA, shift=2)


def dashes(points: np.ndarray, dash: tuple[float, float] | None) -> list[np.ndarray]:
    """Split a polyline into its painted dashes (on, off metres); solid if dash is None."""
    if dash is None:
        return [points]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    on, off = dash
    pieces = []
    for start in np.arange(0.0, arc[-1], on + off):
        s = np.array([start, min(start + on, arc[-1])])
        pieces.append(np.column_stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])]))
    return pieces


def render_ground(camera: PinholeCamera, ground: GroundTexture, look: Look) -> np.ndarray:
    """(H, W, 3) uint8: warped ground texture, level of detail by pixel footprint, sky and haze."""
    w, h = camera.width, camera.height
    img_from_tex = camera.ground_homography() @ np.linalg.inv(ground.texture_from_world)
    warp = {"flags": cv2.INTER_LINEAR, "borderMode": cv2.BORDER_CONSTANT, "borderValue": ground.off_road}
    fine = cv2.warpPerspective(ground.image, img_from_tex, (w, h), **warp).astype(np.float32)
    coarse = cv2.warpPerspective(ground.coarse, img_from_tex, (w, h), **warp).astype(np.float32)

    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    points, hit = camera.unproject_to_ground(np.stack([u, v], axis=-1))
    dist = np.linalg.norm(points[..., :2] - camera.center_world[:2], axis=-1)
    footprint = np.abs(np.gradient(np.nan_to_num(points[..., 0]), axis=1)) + np.abs(
        np.gradient(np.nan_to_num(points[..., 1]), axis=0)
    )
    lod = np.clip((footprint / ground.m_per_px - 1.5) / 4.0, 0.0, 1.0)[..., None]
    img = fine * (1 - lod) + coarse * lod

    haze = (1.0 - np.exp(-np.nan_to_num(dist, nan=1e6) / look.haze_m))[..., None]
    img = img * (1 - haze) + np.array(look.sky_horizon, np.float32) * haze
    t = (np.arange(h, dtype=np.float32) / max(h - 1, 1))[:, None, None]
    sky = np.array(look.sky_top, np.float32) * (1 - t) + np.array(look.sky_horizon, np.float32) * t
    img = np.where(hit[..., None], img, np.broadcast_to(sky, img.shape))
    return img.astype(np.uint8)


def box_corners(pose: Pose, size: tuple[float, float, float]) -> np.ndarray:
    """(8, 3) world corners of a vehicle box: 4 at the ground then 4 on the roof."""
    length, width, height = size
    x, y = length / 2, width / 2
    base = np.array([[x, y], [-x, y], [-x, -y], [x, -y]])
    local = np.concatenate(
        [np.column_stack([base, np.zeros(4)]), np.column_stack([base, np.full(4, height)])]
    )
    return pose.transform_points(local)


# Faces as corner indices, counter-clockwise seen from outside; the first is the roof, the
# others start with their ground edge.
FACES = [(4, 5, 6, 7), (3, 0, 4, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6)]
FRONT_FACE = 1


def draw_vehicles(img: np.ndarray, camera: PinholeCamera, vehicles: list[tuple[Vehicle, Pose]]) -> None:
    """Shadows, then boxes far to near (painter's algorithm), with windows on cars."""
    eye = camera.center_world
    shadow = np.zeros(img.shape[:2], np.uint8)
    for vehicle, pose in vehicles:
        grown = (vehicle.size[0] + 0.6, vehicle.size[1] + 0.6, 0.0)
        poly = camera.project_polygon(box_corners(pose, grown)[:4])
        if poly is not None:
            cv2.fillPoly(shadow, [np.round(poly * 4).astype(np.int32)], 255, cv2.LINE_AA, shift=2)
    if shadow.any():
        img[:] = (img * (1.0 - 0.45 * (shadow[..., None] / 255.0))).astype(np.uint8)
    order = sorted(vehicles, key=lambda vp: -float(np.linalg.norm(vp[1].translation - eye)))
    for vehicle, pose in order:
        corners = box_corners(pose, vehicle.size)
        for k, face in enumerate(FACES):
            quad = corners[list(face)]
            normal = np.cross(quad[1] - quad[0], quad[3] - quad[0])
            normal /= np.linalg.norm(normal)
            if normal @ (eye - quad.mean(axis=0)) <= 0:
                continue  # back face
            shade = 0.55 + 0.45 * max(0.0, float(normal @ SUN))
            _fill_world_polygon(img, camera, quad, tuple(float(c) * shade for c in vehicle.color))
            if k > 0 and (vehicle.kind in ("car", "suv", "bus") or k == FRONT_FACE):
                _fill_world_polygon(img, camera, window(quad, vehicle.size[2]), (70.0 * shade, 60.0, 50.0))


def window(side: np.ndarray, height: float) -> np.ndarray:
    """The glass band of a vertical face (ground edge first): upper part, inset at the ends."""
    a, b = side[0], side[1]
    inset = 0.12 * (b - a)
    lo, hi = np.array([0, 0, 0.6 * height]), np.array([0, 0, 0.92 * height])
    return np.array([a + inset + lo, b - inset + lo, b - inset + hi, a + inset + hi])


def _fill_world_polygon(img: np.ndarray, camera: PinholeCamera, poly: np.ndarray, color: tuple) -> None:
    px = camera.project_polygon(poly)
    if px is not None:
        # near-plane clipped faces can project far outside the image; keep them in int32 range
        px = np.clip(px, -1e5, 1e5)
        cv2.fillPoly(img, [np.round(px * 4).astype(np.int32)], color, cv2.LINE_AA, shift=2)


def apply_look(img: np.ndarray, look: Look, rng: np.random.Generator) -> np.ndarray:
    """Lighting (gain, gamma, tint), sensor noise and optical blur."""
    x = img.astype(np.float32) / 255.0
    x = np.power(np.clip(x * look.gain * np.array(look.tint, np.float32), 0, 1), look.gamma)
    x = x * 255.0 + rng.normal(0.0, look.noise_sigma, x.shape).astype(np.float32)
    if look.blur_sigma > 0.3:
        x = cv2.GaussianBlur(x, (0, 0), look.blur_sigma)
    return np.clip(x, 0, 255).astype(np.uint8)


def render_view(
    camera: PinholeCamera,
    ground: GroundTexture,
    vehicles: list[tuple[Vehicle, Pose]],
    look: Look,
    rng: np.random.Generator,
) -> np.ndarray:
    img = render_ground(camera, ground, look)
    draw_vehicles(img, camera, vehicles)
    return apply_look(img, look, rng)
