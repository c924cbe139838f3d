"""`v2i refine-crossings`: fit a trained network's crossing refiner (shared/model/crossing_refiner.py).

As ``v2i refine`` does for the strip refiner: the network runs over the train split of datasets it
was not trained on, as the vehicle runs it (with the RSU and with the link down), and keeps its
top-k elements. Each predicted crossing within MATCH_M chamfer of a GT crossing gives four
examples, one per edge of its fitted rectangle: the front image (and the RSU's ground tile, where
the strip refiner reads one) along that edge, and for each of its K points the signed distance
along the edge's outward normal to the line of the GT rectangle's edge that faces the same way.
The examples are ``StripExamples`` whose classes are the edge kinds, fitted as the strip
refiner's are but mirrored along the edge. Only the crossing refiner learns; every
other weight, the strip refiner's included, is copied unchanged.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import Tensor

from shared.data.loader import V2IDataset
from shared.map_elements import MapClass, MapElement
from shared.metrics.chamfer_ap import chamfer_scores, resample_elements
from shared.model.config import CrossingsConfig, Precision
from shared.model.crossing_refiner import (
    MAX_TURN_DEG,
    MIN_POINTS,
    CrossingRefiner,
    edge_points,
    edges,
    fit_rectangle,
)
from shared.model.ground_tile import TileView
from shared.model.v2i_hd import V2IHD
from shared.training.checkpoint import save_with_fitted
from shared.training.refine import Camera, StripExamples, fit, service_frames
from shared.training.rescore import fitting_inputs, modes_for, require_fit_sizes

# the decoder's crossings lie further from their GT than its lines (stage 19: about 1 m off-centre
# and 1.4 times as deep), so the net for examples is wider than the strip refiner's 1.5 m
MATCH_M = 2.5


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
    match_m: float = MATCH_M,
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
    rects, kinds, strips, _ = refiner.strips_of([crossings[i] for i in picked], *camera, tile=tile)
    reach = float(refiner.along_normal[-1])
    targets = [
        edge_targets(rects[n].cpu(), truths[nearest[i]], refiner.points, reach) for n, i in enumerate(picked)
    ]
    across, usable = torch.cat([t for t, _ in targets]).float(), torch.cat([u for _, u in targets])
    keep = usable.sum(1) >= MIN_POINTS  # an edge the fit can place: enough of it has a target
    if not keep.any():
        return None
    return StripExamples(strips.cpu()[keep].half(), kinds.cpu()[keep], across[keep], usable[keep])


def collect(
    model: V2IHD,
    refiner: CrossingRefiner,
    datasets: list[V2IDataset],
    stride: int,
    device: torch.device,
    match_m: float = MATCH_M,
    progress: bool = True,
) -> StripExamples:
    """The edge examples of every ``stride``-th train sample of each dataset, in each of
    ``modes_for(model)``, with the tile the network's strip refiner reads where it reads one."""
    cells = model.tile_grid() if model.reads_tiles else None
    frames = service_frames(model, datasets, stride, device, "refine-crossings", progress, cells)
    found = [
        got
        for items, gt, camera, tile in frames
        if (got := examples_of(refiner, [e for e, _ in items], gt, camera, match_m, tile)) is not None
    ]
    if not found:
        raise ValueError("no predicted crossing lies near a GT crossing in these datasets: nothing to fit")
    return StripExamples.cat(found)


def refine_crossings_checkpoint(
    checkpoint: Path,
    data_dirs: list[Path],
    out: Path,
    command: str,
    settings: CrossingsConfig,
    steps: int = 2000,
    stride: int = 2,
    precision: Precision = "bf16",
    match_m: float = MATCH_M,
    device: str | None = None,
    progress: bool = True,
) -> dict:
    """Fit ``checkpoint``'s crossing refiner on ``data_dirs`` and write checkpoint + crossing
    refiner to ``out`` in the shipped form (atomically). Returns what the metadata records."""
    require_fit_sizes(width=settings.width, steps=steps, every=stride)
    payload, model, datasets = fitting_inputs(checkpoint, data_dirs, out, "refined", device)
    model.set_precision(precision)
    on = next(model.parameters()).device
    refiner = CrossingRefiner(
        settings.width, settings.points, settings.reach_m, settings.step_m, model.cfg.refiner.points
    ).to(on)
    examples = collect(model, refiner, datasets, stride, on, match_m, progress)
    refiner.cpu()
    before = float(examples.offsets[examples.usable].abs().mean())
    after = fit(refiner, examples, steps, mirror=mirror_along)
    fitted = {
        "data": [str(d) for d in data_dirs],
        "modes": modes_for(model),
        "edges": len(examples),
        "points": int(examples.usable.sum()),
        "steps": steps,
        "precision": precision,
        "match_m": match_m,
        "offset_error_m": {"before": round(before, 4), "after": round(after, 4)},
        "command": command,
    }
    save_with_fitted(payload, out, "crossings", refiner, settings.model_dump(mode="json"), fitted)
    return fitted
