"""Fitting the placement scorer (shared/pipeline/placement_scorer.py), the last head ``v2i fit`` fits.

The pipeline runs over the fitting data as in service up to its refiners, with the placement
settings of the profile the scorer serves (``PlacementScorerFit.profile``). Each kept element gives
one row: its ``placement_features`` and its grade, the share of the thresholds within which it
lies (chamfer) of a GT element of its class in the frame. A logistic regression per class learns
the grades.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from shared.map_elements import CLASSES, MapElement
from shared.metrics.chamfer_ap import DEFAULT_THRESHOLDS, chamfer_scores, resample_elements
from shared.pipeline.placement_scorer import PlacementScorer, frame_features
from shared.training.fit import FitContext, service_frames

L2 = 1e-3  # ridge on the standardized weights: a class with few rows keeps near the plain score


@dataclass
class PlacementRows:
    """features (R, F), classes (R,), grades (R,) in [0, 1]."""

    features: Tensor
    classes: Tensor
    grades: Tensor


def grades_of(elements: list[MapElement], gt: list[MapElement]) -> np.ndarray:
    """One frame's elements and its GT -> (E,) the share of the thresholds within which each lies
    (symmetric chamfer) of the nearest GT element of its class (0 where the frame has none)."""
    out = np.zeros(len(elements))
    for cls in CLASSES:
        mine = [i for i, e in enumerate(elements) if e.cls is cls]
        truths = [g for g in gt if g.cls is cls]
        if not mine or not truths:
            continue
        distance = -chamfer_scores(resample_elements([elements[i] for i in mine]), resample_elements(truths))
        nearest = distance.min(1)[:, None]
        out[mine] = (nearest < np.asarray(DEFAULT_THRESHOLDS)[None]).mean(1)
    return out


def collect(context: FitContext, stride: int) -> PlacementRows:
    """Every ``stride``-th fitting sample, in each of the context's modes, placed as the served
    profile places it -> one row per kept element."""
    profile = context.cfg.profiles[context.cfg.placement_scorer.profile]
    pipeline = context.pipeline(profile.model_copy(update={"placement_scores": False, "memory": None}))
    features, classes, grades = [], [], []
    frames = service_frames(
        pipeline,
        context.datasets,
        stride,
        context.modes,
        "placement scorer",
        context.progress,
        pipeline.tile_grid,
    )
    for f in frames:
        if not f.items:
            continue
        x, k = frame_features(f.items, f.cues)
        features.append(x)
        classes.append(k)
        grades.append(torch.from_numpy(grades_of([e for e, _ in f.items], f.gt)).float())
    if not features:
        raise ValueError("the network kept no element in these datasets: nothing to fit")
    return PlacementRows(torch.cat(features), torch.cat(classes), torch.cat(grades))


def logistic(z: Tensor, y: Tensor, steps: int) -> tuple[Tensor, Tensor]:
    """(R, F) standardized features, (R,) grades in [0, 1] -> weights (F,) and bias () of the
    ridge logistic regression, by at most ``steps`` L-BFGS iterations."""
    w = torch.zeros(z.shape[1], dtype=z.dtype, requires_grad=True)
    b = torch.zeros((), dtype=z.dtype, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=steps, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        value = F.binary_cross_entropy_with_logits(z @ w + b, y) + L2 * (w**2).sum()
        value.backward()
        return value

    opt.step(closure)
    return w.detach(), b.detach()


def fit(rows: PlacementRows, steps: int = 200) -> tuple[PlacementScorer, dict[str, float]]:
    """Per class, ``logistic`` on the standardized features, folded back into the features' units
    -> the scorer and each class's mean binary cross-entropy."""
    scorer = PlacementScorer()
    losses = {}
    for k, cls in enumerate(CLASSES):
        mine = rows.classes == k
        if not mine.any():
            continue
        x, y = rows.features[mine].double(), rows.grades[mine].double()
        mean, scale = x.mean(0), x.std(0, correction=0).clamp(min=1e-6)  # a constant feature stays 0
        w, b = logistic((x - mean) / scale, y, steps)
        with torch.no_grad():
            raw = w / scale
            scorer.weight[k] = raw.float()
            scorer.bias[k] = float(b - (raw * mean).sum())
        loss = F.binary_cross_entropy_with_logits(x @ raw + b - (raw * mean).sum(), y)
        losses[cls.value] = round(float(loss), 4)
    return scorer, losses


def fit_placement_scorer(context: FitContext) -> tuple[PlacementScorer, bool, dict]:
    """``v2i fit``'s last head: the placement scorer, its setting and what the metadata records."""
    settings = context.cfg.placement_scorer
    rows = collect(context, settings.every)
    scorer, losses = fit(rows, settings.steps)
    record = {
        "elements": len(rows.grades),
        "profile": settings.profile,
        "steps": settings.steps,
        "every": settings.every,
        "precision": context.cfg.precision,
        "mean_grade": round(float(rows.grades.mean()), 4),
        "bce": losses,
    }
    return scorer, True, record
