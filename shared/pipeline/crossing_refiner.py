"""Crossing refinement: place each decoded pedestrian crossing as a rectangle whose four edges are
read from the images.

A crossing is a painted rectangle across an arm of the road, but the decoder draws it as a ring
of 20 points, and the strip refiner (shared/pipeline/strip_refiner.py) moves each point on its own along
a normal that turns at the corners, so a ring's depth and centre drift apart from the stripes'.
This refiner fits a rectangle to each predicted ring (``fit_rectangle``), then for each
edge reads the front image, and the RSU's ground tile where the link brought one, on K points
along the edge and T offsets along its outward normal, and predicts where on each strip the edge
lies; a line fitted through those (weighted by how sure each is) moves and turns the edge as one,
so the evidence of every stripe end along it counts, where a point of the ring sees at most one.
A turned rectangle misplaces a long edge's ends, so the four edges' turns, each weighted by how
well its points pin it, turn the rectangle, and its corners follow from the four edges.
Fitted after training by ``v2i fit`` (shared/training/fit_crossing_refiner.py); the scores are
not changed.
Shapes: crossings E, edges 4 E, points along an edge K, offsets T, channels S.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from shared.map_elements import MapClass, MapElement, resample_many
from shared.pipeline.ground_tile import TileView
from shared.pipeline.strip_refiner import (
    FRONT_CHANNELS,
    MIN_CONFIDENCE,
    TILE_CHANNELS,
    dilated_body,
    offsets,
    placement_cues,
    sample_strips,
    strip_input,
)

RING_SAMPLES = 100  # points the predicted ring is resampled to before its rectangle is fitted
# the share of the ring's points trimmed off each end of each axis before the extent is read: the
# decoder's rings bulge at the corners, and an enclosing box (cv2.minAreaRect) made the val
# crossings' AP worse (8.7 -> 7.5), trimming 5% along the long axis and 10% across it better (9.6)
TRIM_LONG, TRIM_SHORT = 5.0, 10.0
EDGE_SPAN = 0.9  # the share of each edge's length the K points cover (its corners are the others')
MIN_HALF_M = 0.25  # the smallest half extent an edge move may leave
MIN_POINTS = 3  # an edge with fewer seen, clear points along it stays where it is
MAX_TURN_DEG = 20.0  # the largest turn fitted (the fit's examples turn by at most this much)


def fit_rectangle(ring: np.ndarray) -> np.ndarray:
    """(N, 2) metres, a closed ring -> (6,): centre x, y, the long axis' unit direction x, y, and
    the half extents along it and across it (``fit_rectangles`` of one)."""
    return fit_rectangles([ring])[0]


def fit_rectangles(rings: list[np.ndarray]) -> np.ndarray:
    """E closed rings, (N, 2) metres each -> (E, 6) rectangles, as ``fit_rectangle`` describes:
    the minimum-area rectangle's axes (cv2.minAreaRect) and the ring's trimmed extents along them."""
    dense = resample_many(rings, RING_SAMPLES, [True] * len(rings))  # (E, S, 2)
    boxes = [cv2.minAreaRect(d.astype(np.float32)) for d in dense]
    centre = np.array([b[0] for b in boxes], dtype=np.float64)  # (E, 2)
    theta = np.deg2rad([angle if w >= h else angle + 90.0 for _, (w, h), angle in boxes])
    u = np.stack([np.cos(theta), np.sin(theta)], axis=1)  # (E, 2)
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)
    rel = dense - centre[:, None]
    along, across = (rel * u[:, None]).sum(-1), (rel * v[:, None]).sum(-1)  # (E, S)
    lo_u, hi_u = np.percentile(along, [TRIM_LONG, 100 - TRIM_LONG], axis=1)
    lo_v, hi_v = np.percentile(across, [TRIM_SHORT, 100 - TRIM_SHORT], axis=1)
    centre = centre + u * ((lo_u + hi_u) / 2)[:, None] + v * ((lo_v + hi_v) / 2)[:, None]
    half = np.maximum(np.stack([(hi_u - lo_u) / 2, (hi_v - lo_v) / 2], axis=1), MIN_HALF_M)
    return np.concatenate([centre, u, half], axis=1)


def edges(rects: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(E, 6) rectangles (``fit_rectangle``) -> per edge (E, 4): the midpoints (E, 4, 2), outward
    normals (E, 4, 2), half lengths (E, 4) and distances from the centre (E, 4). Edges in the order
    +u, -u (the ends of the long axis), +v, -v (the long sides)."""
    centre, u, half = rects[:, :2], rects[:, 2:4], rects[:, 4:6]
    v = torch.stack([-u[:, 1], u[:, 0]], dim=1)
    normals = torch.stack([u, -u, v, -v], dim=1)
    distance = half[:, [0, 0, 1, 1]]
    half_length = half[:, [1, 1, 0, 0]]
    return centre[:, None] + normals * distance[..., None], normals, half_length, distance


def edge_points(rects: Tensor, points: int) -> tuple[Tensor, Tensor, Tensor]:
    """(E, 6) rectangles -> points (4 E, K, 2) along each edge, its outward normals (4 E, K, 2)
    and the points' positions along the edge from its midpoint (4 E, K) metres, in the direction
    of the normal turned by +90 degrees."""
    mid, normals, half_length, _ = edges(rects)
    tangent = torch.stack([-normals[..., 1], normals[..., 0]], dim=-1)
    s = torch.linspace(-EDGE_SPAN, EDGE_SPAN, points, dtype=rects.dtype, device=rects.device)
    along = half_length[..., None] * s  # (E, 4, K)
    pts = mid[:, :, None] + tangent[:, :, None] * along[..., None]
    normals = normals[:, :, None].expand(-1, -1, points, -1)
    return pts.flatten(0, 1), normals.flatten(0, 1), along.flatten(0, 1)


def edge_lines(moves: Tensor, weights: Tensor, along: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Each point's move along the outward normal (4 E, K) metres, how much it counts (4 E, K)
    and where it lies along the edge (4 E, K) metres -> per edge the weighted least-squares line
    through them: its move at the midpoint (4 E,), its slope (4 E,; metres out per metre along)
    and how well its points pin that slope (4 E,; the weighted spread of their positions)."""
    total = weights.sum(1).clamp(min=1e-6)
    centre = (weights * along).sum(1) / total
    spread = (weights * (along - centre[:, None]) ** 2).sum(1)
    mean_move = (weights * moves).sum(1) / total
    slope = (weights * (along - centre[:, None]) * moves).sum(1) / spread.clamp(min=1e-6)
    return mean_move - slope * centre, slope, spread


def moved_rectangles(rects: Tensor, shifts: Tensor, turn: Tensor | None = None) -> Tensor:
    """(E, 6) rectangles, (E, 4) outward moves of their edges' midpoints (m) and (E,) turns
    (radians, counter-clockwise, about the moved centre) -> the (E, 6) rectangles."""
    centre, u, half = rects[:, :2], rects[:, 2:4], rects[:, 4:6]
    v = torch.stack([-u[:, 1], u[:, 0]], dim=1)
    plus, minus = shifts[:, [0, 2]], shifts[:, [1, 3]]  # (E, 2) along u and along v
    new_half = (half + (plus + minus) / 2).clamp(min=MIN_HALF_M)
    slide = (plus - minus) / 2
    new_centre = centre + u * slide[:, :1] + v * slide[:, 1:]
    if turn is not None:
        cos, sin = turn.cos()[:, None], turn.sin()[:, None]
        u = torch.cat([cos * u[:, :1] - sin * u[:, 1:], sin * u[:, :1] + cos * u[:, 1:]], dim=1)
    return torch.cat([new_centre, u, new_half], dim=1)


def corners(rect: np.ndarray) -> np.ndarray:
    """(6,) rectangle -> its (4, 2) corners, counter-clockwise."""
    c, u, (hu, hv) = rect[:2], rect[2:4], rect[4:6]
    v = np.array([-u[1], u[0]])
    return np.stack([c - u * hu - v * hv, c + u * hu - v * hv, c + u * hu + v * hv, c - u * hu + v * hv])


class CrossingRefiner(nn.Module):
    """(4 E, S, K, T) edge strips, edge kinds (4 E,) -> (4 E, K, T) logits over the offsets along
    the outward normal at each point of each edge; S = the 4 front channels and the 2 of the RSU
    tile (zero and unseen without one). Kind 0 is an end of the long axis (at a kerb), 1 a long
    side (across the road). Convolutions over the (K, T) strip image, dilated along the edge, so
    that a point between two stripes sees where its neighbours' stripes end."""

    def __init__(self, width: int, points: int, reach_m: float, step_m: float, ring_points: int) -> None:
        super().__init__()
        self.points, self.ring_points = points, ring_points
        self.channels_last = False  # for_inference
        self.register_buffer("along_normal", offsets(reach_m, step_m), persistent=False)
        self.channels = FRONT_CHANNELS + TILE_CHANNELS
        self.body = dilated_body(self.channels + 2, width, (1, 1, 2, 4, 1), max_across=2)
        self.head = nn.Conv2d(width, 1, 1)

    def forward(self, strips: Tensor, kinds: Tensor) -> Tensor:
        n, _, k, t = strips.shape
        onehot = F.one_hot(kinds, 2).to(strips.dtype)[:, :, None, None].expand(n, -1, k, t)
        return self.head(self.body(strip_input(self, torch.cat([strips, onehot], dim=1))))[:, 0]

    def strips_of(
        self,
        rects: Tensor,
        image: Tensor,
        intrinsics: Tensor,
        cam_from_ego: Tensor,
        tile: TileView | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Rectangles (E, 6) (``fit_rectangles``), one camera and the RSU tile if any -> the edges'
        kinds (4 E,), the strips (4 E, S, K, T) the CNN reads and where its points lie along each
        edge (4 E, K) metres."""
        pts, normals, along = edge_points(rects, self.points)
        ground = pts[:, :, None] + self.along_normal[None, None, :, None] * normals[:, :, None]
        strips = sample_strips(image, intrinsics, cam_from_ego, ground)
        n, _, k, t = strips.shape
        rsu = strips.new_zeros(n, TILE_CHANNELS, k, t) if tile is None else tile.strips(ground).to(strips)
        kinds = torch.tensor([0, 0, 1, 1], device=image.device).repeat(len(rects))
        return kinds, torch.cat([strips, rsu], dim=1), along

    def seen(self, strips: Tensor) -> Tensor:
        """(4 E, S, K, T) edge strips -> (4 E, K) bool: whether a camera (the front one or the
        RSU's tile) sees each point of each edge."""
        return strips[:, [FRONT_CHANNELS - 1, self.channels - 1], :, strips.shape[-1] // 2].amax(1) > 0.5

    def moves(self, prob: Tensor, strips: Tensor, along: Tensor) -> tuple[Tensor, Tensor]:
        """(4 E, K, T) probabilities over the offsets, their strips and the points' places along
        their edges -> (E, 4) outward moves of the edges' midpoints (m) and (E,) turns of the
        rectangles (radians).

        Each point counts by its peak probability where a camera sees it and the peak is clear
        (``MIN_CONFIDENCE``); an edge with fewer than MIN_POINTS such points does not move. A
        rectangle's turn is its edges' turns averaged by how well each is pinned, within
        ±MAX_TURN_DEG."""
        expected = (prob * self.along_normal).sum(-1)  # (4 E, K)
        peak = prob.max(-1).values
        counted = self.seen(strips) & (peak > MIN_CONFIDENCE)
        weights = peak * counted
        shift, slope, spread = edge_lines(expected, weights, along)
        sure = counted.sum(1) >= MIN_POINTS
        shift = torch.where(sure, shift, torch.zeros_like(shift)).view(-1, 4)
        # the edge frames (along the edge, out along the normal) are mirror images of the ego
        # frame, so an edge turned counter-clockwise by a has slope -tan(a)
        turns, pinned = (-torch.atan(slope)).view(-1, 4), (spread * sure).view(-1, 4)
        turn = (turns * pinned).sum(1) / pinned.sum(1).clamp(min=1e-6)
        limit = np.deg2rad(MAX_TURN_DEG)
        return shift, turn.clamp(-limit, limit)

    @torch.no_grad()
    def place(
        self,
        elements: list[MapElement],
        image: Tensor,
        intrinsics: Tensor,
        cam_from_ego: Tensor,
        tile: TileView | None = None,
        passes: int = 1,
    ) -> tuple[list[MapElement], Tensor]:
        """One frame's elements (ego metres), its front camera (``front_inputs``' tensors) and the
        RSU's ground tile if the link brought one -> the same elements, each crossing replaced by
        its refined rectangle as ``ring_points`` points, the others unchanged; and how sure each
        crossing's placement is: (E, 2) ``placement_cues`` over the points of its four edges
        in the last pass (zero for the other elements).

        Each of ``passes`` after the first fits the rectangle again to the last one's ring and
        reads its edges there: an edge more than a strip's reach off, or one the turn moved, is
        then read where it lies."""
        cues = torch.zeros(len(elements), 2)
        picked = [i for i, e in enumerate(elements) if e.cls is MapClass.PED_CROSSING]
        if not picked:
            return list(elements), cues
        rings = [elements[i].points[:, :2] for i in picked]
        for _ in range(passes):
            rects = torch.from_numpy(fit_rectangles(rings)).float().to(image.device)
            rects, cues[picked] = self.moved(rects, (image, intrinsics, cam_from_ego), tile)
            # the next pass fits its rectangle to this ring again: measured, that beats moving
            # the rectangle on as it is (its trimmed extents steady the edges each pass)
            corners_m = [corners(r) for r in rects.double().cpu().numpy()]
            rings = list(resample_many(corners_m, self.ring_points, [True] * len(rects)))
        out = list(elements)
        for i, ring in zip(picked, rings, strict=True):
            out[i] = MapElement(MapClass.PED_CROSSING, ring)
        return out, cues

    def moved(
        self, rects: Tensor, camera: tuple[Tensor, Tensor, Tensor], tile: TileView | None
    ) -> tuple[Tensor, Tensor]:
        """One pass of ``place``: rectangles (E, 6) -> the same moved and turned where the images
        put their edges, and their (E, 2) cues; camera: (image, intrinsics, cam_from_ego)."""
        kinds, strips, along = self.strips_of(rects, *camera, tile)
        prob = self.forward(strips, kinds).float().softmax(-1)  # (4 E, K, T)
        shift, turn = self.moves(prob, strips, along)
        n, k, t = len(rects), self.points, prob.shape[-1]
        seen = self.seen(strips).view(n, 4 * k)
        cues = placement_cues(prob.view(n, 4 * k, t), self.along_normal, seen).cpu()
        return moved_rectangles(rects, shift, turn), cues
