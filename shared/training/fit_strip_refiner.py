"""Fitting the strip refiner (shared/pipeline/strip_refiner.py), the second head ``v2i fit`` fits.

The network and the rescorer run over the fitting data as in service and keep each frame's best
pairs (``fit.service_frames``). Each element that lies within ``match_m`` chamfer of a GT element
of its class becomes an example: its P points, the front image along their normals, and for each
point the signed distance along its normal to that GT element (a refiner that reads the RSU's
ground tile gets the tile each frame's RSU would have sent).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import shapely
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from shared.geometry import BevGrid
from shared.map_elements import MapElement
from shared.metrics.chamfer_ap import chamfer_scores, resample_elements
from shared.pipeline.config import StripRefinerHead
from shared.pipeline.ground_tile import TileView
from shared.pipeline.strip_refiner import StripRefiner
from shared.training.fit import FitContext, ServiceFrame, service_frames

ALONG_M = 0.3  # a point whose nearest GT point lies further along the element has no target
MIN_POINTS = 3  # an element with fewer points that have a target is not an example


@dataclass
class StripExamples:
    """strips (E, S, P, T) float16 (``StripRefiner``'s S channels), classes (E,), offsets (E, P)
    metres, usable (E, P) bool."""

    strips: Tensor
    classes: Tensor
    offsets: Tensor
    usable: Tensor

    def __len__(self) -> int:
        return len(self.classes)

    @classmethod
    def cat(cls, parts: list[StripExamples]) -> StripExamples:
        """Examples gathered frame by frame -> one set."""
        return cls(
            *(torch.cat([getattr(p, k) for p in parts]) for k in ("strips", "classes", "offsets", "usable"))
        )


def normal_offsets(
    points: np.ndarray, normals: np.ndarray, truth: MapElement, reach_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(P, 2) points and their normals, the GT element -> the signed distance along each normal
    to the GT's nearest point (P,), and whether that is a target (P,): within the strip, and not
    further along the element than ALONG_M (a point past the GT's end has no place on it)."""
    ring = truth.points[:, :2]
    line = shapely.LineString(np.concatenate([ring, ring[:1]]) if truth.closed else ring)
    nearest = shapely.get_coordinates(
        shapely.line_interpolate_point(line, shapely.line_locate_point(line, shapely.points(points)))
    )
    d = nearest - points
    across = (d * normals).sum(1)
    along = np.abs(d[:, 0] * normals[:, 1] - d[:, 1] * normals[:, 0])
    return across, (np.abs(across) < reach_m - 0.05) & (along < ALONG_M)


def examples_of(
    refiner: StripRefiner,
    elements: list[MapElement],
    gt: list[MapElement],
    camera: tuple[Tensor, Tensor, Tensor],
    match_m: float,
    tile: TileView | None = None,
) -> StripExamples | None:
    """One frame's predicted elements, its GT, its front camera (image, intrinsics, cam_from_ego)
    and its RSU ground tile if any -> the examples among them: the elements within ``match_m``
    chamfer of a GT element of their class (None if there is none)."""
    picked, offsets, usable = [], [], []
    reach = float(refiner.along_normal[-1])
    pts, normals, classes, strips = refiner.strips_of(elements, *camera, tile=tile)
    pts_np, normals_np = pts.cpu().double().numpy(), normals.cpu().double().numpy()
    for i, e in enumerate(elements):
        same = [g for g in gt if g.cls == e.cls]
        if not same:
            continue
        distance = -chamfer_scores(resample_elements([e]), resample_elements(same))[0]
        j = int(np.argmin(distance))
        if distance[j] >= match_m:
            continue
        across, ok = normal_offsets(pts_np[i], normals_np[i], same[j], reach)
        if ok.sum() >= MIN_POINTS:
            picked.append(i)
            offsets.append(torch.from_numpy(across).float())
            usable.append(torch.from_numpy(ok))
    if not picked:
        return None
    keep = torch.tensor(picked)
    return StripExamples(
        strips[keep.to(strips.device)].cpu().half(),
        classes[keep.to(classes.device)].cpu(),
        torch.stack(offsets),
        torch.stack(usable),
    )


def gather_examples(
    context: FitContext,
    stride: int,
    task: str,
    tile_cells: BevGrid | None,
    examples: Callable[[ServiceFrame], StripExamples | None],
) -> StripExamples:
    """Every ``stride``-th fitting sample, in each of the context's modes, through the pipeline
    fitted so far -> the ``examples`` each frame gives, as one set (ValueError if none does);
    ``task`` names the progress bar, ``tile_cells`` the ground tile the fitted head reads."""
    frames = service_frames(
        context.pipeline(), context.datasets, stride, context.modes, task, context.progress, tile_cells
    )
    found = [got for frame in frames if (got := examples(frame)) is not None]
    if not found:
        raise ValueError(f"{task}: no prediction lies near a GT element in these datasets: nothing to fit")
    return StripExamples.cat(found)


def collect(context: FitContext, refiner: StripRefiner, stride: int, match_m: float) -> StripExamples:
    """The examples (``examples_of``) of every ``stride``-th fitting sample, with the RSU ground
    tile where the refiner reads one."""
    cells = context.tile_cells(context.cfg.strip_refiner.head.rsu_tile_m)
    return gather_examples(
        context,
        stride,
        "strip refiner",
        cells,
        lambda f: examples_of(refiner, [e for e, _ in f.items], f.gt, f.camera, match_m, f.tile),
    )


def strip_loss(refiner: nn.Module, logits: Tensor, offsets: Tensor, usable: Tensor) -> Tensor:
    """(E, P, T) logits, (E, P) target offsets, (E, P) usable -> the mean over usable points of the
    cross-entropy of the nearest offset bin plus twice the L1 error of the expected offset (m)."""
    grid = refiner.along_normal
    step = float(grid[1] - grid[0])
    bins = ((offsets - grid[0]) / step).round().clamp(0, len(grid) - 1).long()
    ce = F.cross_entropy(logits.flatten(0, 1), bins.flatten(), reduction="none").view_as(offsets)
    l1 = ((logits.softmax(-1) * grid).sum(-1) - offsets).abs()
    weight = usable.float()
    return ((ce + 2.0 * l1) * weight).sum() / weight.sum().clamp(min=1.0)


def normalized(strips: Tensor) -> Tensor:
    """Stored strips -> what the CNN reads: float32 (the image is already normalized)."""
    return strips.float()


Mirror = Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor, Tensor]]


def mirror_across(strips: Tensor, offsets: Tensor, usable: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(B, S, P, T) strips, (B, P) offsets and usable -> the same mirrored across the element: the
    strips flipped along the normal, the offsets' signs with them."""
    return strips.flip(3), -offsets, usable


def fit(
    refiner: nn.Module,
    examples: StripExamples,
    steps: int,
    batch: int = 128,
    lr: float = 2e-3,
    seed: int = 0,
    mirror: Mirror = mirror_across,
) -> float:
    """Fit the refiner (``StripRefiner`` or ``CrossingRefiner``) to the examples (AdamW, one-cycle
    schedule; each batch ``mirror``-ed half the time) -> the mean L1 error (m) of the expected
    offset over all usable points after the fit."""
    torch.manual_seed(seed)
    opt = torch.optim.AdamW(refiner.parameters(), lr / 2, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=steps)
    refiner.train()
    for _ in range(steps):
        picked = torch.randint(0, len(examples), (min(batch, len(examples)),))
        given = (normalized(examples.strips[picked]), examples.offsets[picked], examples.usable[picked])
        flipped = mirror(*given)
        flip = torch.rand(len(picked)) < 0.5
        strips, offsets, usable = (
            torch.where(flip.view(-1, *[1] * (a.dim() - 1)), b, a)
            for a, b in zip(given, flipped, strict=True)
        )
        loss = strip_loss(refiner, refiner(strips, examples.classes[picked]), offsets, usable)
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
    refiner.eval()
    return mean_error(refiner, examples)


@torch.no_grad()
def mean_error(refiner: nn.Module, examples: StripExamples, chunk: int = 1024) -> float:
    """Mean |expected offset - target| (m) over the usable points."""
    total, count = 0.0, 0
    for start in range(0, len(examples), chunk):
        part = slice(start, start + chunk)
        logits = refiner(normalized(examples.strips[part]), examples.classes[part])
        error = ((logits.softmax(-1) * refiner.along_normal).sum(-1) - examples.offsets[part]).abs()
        total += float(error[examples.usable[part]].sum())
        count += int(examples.usable[part].sum())
    return total / max(count, 1)


def fit_strip_refiner(context: FitContext) -> tuple[StripRefiner, StripRefinerHead, dict]:
    """``v2i fit``'s second head: the strip refiner, its settings and what the metadata records."""
    settings = context.cfg.strip_refiner
    head = settings.head
    if head.rsu_tile_m > 0 and context.modes == ["v"]:
        raise ValueError(
            f"strip_refiner.head.rsu_tile_m: {context.ckpt.path} was trained vehicle-only (train.mode v): "
            "it never fuses an RSU, so its refiner would never see a tile"
        )
    refiner = StripRefiner(head.width, head.points, head.reach_m, head.step_m, head.rsu_tile_m > 0)
    examples = collect(context, refiner, settings.every, settings.match_m)
    before = float((examples.offsets.abs() * examples.usable).sum() / examples.usable.sum())
    after = fit(refiner, examples, settings.steps)
    record = {
        "elements": len(examples),
        "steps": settings.steps,
        "every": settings.every,
        "precision": context.cfg.precision,
        "match_m": settings.match_m,
        "offset_error_m": {"before": round(before, 4), "after": round(after, 4)},
    }
    return refiner, head, record
