"""Fitting the crossing refiner (shared/pipeline/crossing_refiner.py), the third head ``v2i fit`` fits.

As for the strip refiner: the network and the rescorer run over the fitting data as in service
and keep each frame's best pairs. Each predicted crossing within ``match_m`` chamfer of a GT
crossing gives four examples, one per edge of its fitted rectangle: the front image (and the
RSU's ground tile, where the strip refiner reads one) along that edge, and for each of its K
points the signed distance along the edge's outward normal to the line of the GT rectangle's edge
that faces the same way. The examples are ``StripExamples`` whose classes are the edge kinds,
fitted as the strip refiner's are but mirrored along the edge.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from shared.map_elements import MapClass, MapElement
from shared.metrics.chamfer_ap import chamfer_scores, resample_elements
from shared.pipeline.config import CrossingRefinerHead
from shared.pipeline.crossing_refiner import (
    MAX_TURN_DEG,
    MIN_POINTS,
    CrossingRefiner,
    edge_points,
    edges,
    fit_rectangle,
    fit_rectangles,
)
from shared.pipeline.ground_tile import TileView
from shared.pipeline.pipeline import Camera
from shared.training.fit import FitContext
from shared.training.fit_strip_refiner import StripExamples, fit, gather_examples

PAST_END_M = 0.3  # a point that meets the GT edge's line further past its end has no target


def edge_targets(rect: Tensor, truth: MapElement, points: int, reach_m: float) -> tuple[Tensor, Tensor]:
    """One predicted rectangle (6,), its GT crossing and the K points per edge -> for each point of
    each edge the signed distance along its outward normal to the line of the GT edge that faces
    most nearly the same way (4, K), and whether that is a target (4, K): the edges turned by at
    most MAX_TURN_DEG, the distance within the strip, and the point not past that GT edge's end."""
    gt = torch.from_numpy(fit_rectangle(truth.points[:, :2])).to(rect)[None]
    pts, normals, _ = edge_points(rect[None], points)  # (4, K, 2) each
    gt_mid, gt_normals, gt_half, _ = edges(gt)
    facing = normals[:, 0] @ gt_normals[0].T  # (4, 4) cosines
    best = facing.argmax(1)
    g, gn = gt_mid[0, best][:, None], gt_normals[0, best][:, None]  # (4, 1, 2)
    across = ((g - pts) * gn).sum(-1) / (normals * gn).sum(-1).clamp(min=1e-3)  # (4, K)
    met = pts + across[..., None] * normals
    tangent = torch.stack([-gn[..., 1], gn[..., 0]], dim=-1)
    past = ((met - g) * tangent).sum(-1).abs() - gt_half[0, best][:, None]
    turned = facing.max(1).values > math.cos(math.radians(MAX_TURN_DEG))
    usable = turned[:, None] & (across.abs() < reach_m - 0.05) & (past < PAST_END_M)
    return across, usable


def mirror_along(strips: Tensor, offsets: Tensor, usable: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(B, S, K, T) edge strips, (B, K) offsets and usable -> the same mirrored along the edge: the
    points in reverse order, each keeping its offset along the outward normal."""
    return strips.flip(2), offsets.flip(1), usable.flip(1)


def examples_of(
    refiner: CrossingRefiner,
    elements: list[MapElement],
    gt: list[MapElement],
    camera: Camera,
    match_m: float,
    tile: TileView | None = None,
) -> StripExamples | None:
    """One frame's predicted elements, its GT, its front camera and its RSU ground tile if any ->
    the edge examples of its crossings within ``match_m`` chamfer of a GT crossing, each edge with at
    least MIN_POINTS targets (None if none)."""
    crossings = [e for e in elements if e.cls is MapClass.PED_CROSSING]
    truths = [g for g in gt if g.cls is MapClass.PED_CROSSING]
    if not crossings or not truths:
        return None
    distance = -chamfer_scores(resample_elements(crossings), resample_elements(truths))  # (Ep, Eg)
    nearest = distance.argmin(1)
    picked = [i for i in range(len(crossings)) if distance[i, nearest[i]] < match_m]
    if not picked:
        return None
    rects = torch.from_numpy(fit_rectangles([crossings[i].points[:, :2] for i in picked])).float()
    kinds, strips, _ = refiner.strips_of(rects.to(camera[0].device), *camera, tile=tile)
    reach = float(refiner.along_normal[-1])
    targets = [
        edge_targets(rects[n].cpu(), truths[nearest[i]], refiner.points, reach) for n, i in enumerate(picked)
    ]
    across, usable = torch.cat([t for t, _ in targets]).float(), torch.cat([u for _, u in targets])
    keep = usable.sum(1) >= MIN_POINTS  # an edge the fit can place: enough of it has a target
    if not keep.any():
        return None
    return StripExamples(strips.cpu()[keep].half(), kinds.cpu()[keep], across[keep], usable[keep])


def collect(context: FitContext, refiner: CrossingRefiner, stride: int, match_m: float) -> StripExamples:
    """The edge examples of every ``stride``-th fitting sample, with the tile the strip refiner
    reads where it reads one."""
    cells = context.tile_cells(context.ckpt.heads.tile_m)
    return gather_examples(
        context,
        stride,
        "crossing refiner",
        cells,
        lambda f: examples_of(refiner, [e for e, _ in f.items], f.gt, f.camera, match_m, f.tile),
    )


def fit_crossing_refiner(context: FitContext) -> tuple[CrossingRefiner, CrossingRefinerHead, dict]:
    """``v2i fit``'s third head: the crossing refiner, its settings and what the metadata records."""
    settings = context.cfg.crossing_refiner
    head = settings.head
    refiner = CrossingRefiner(
        head.width, head.points, head.reach_m, head.step_m, context.ckpt.heads.ring_points
    )
    examples = collect(context, refiner, settings.every, settings.match_m)
    before = float(examples.offsets[examples.usable].abs().mean())
    after = fit(refiner, examples, settings.steps, mirror=mirror_along)
    record = {
        "edges": len(examples),
        "points": int(examples.usable.sum()),
        "steps": settings.steps,
        "every": settings.every,
        "precision": context.cfg.precision,
        "match_m": settings.match_m,
        "offset_error_m": {"before": round(before, 4), "after": round(after, 4)},
    }
    return refiner, head, record
