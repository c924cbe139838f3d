"""`v2i rescore-placed`: fit a refined network's scores after placement (shared/model/placement_scorer.py).

As ``v2i refine`` does: the network runs over the train split of datasets it was not trained on,
as the vehicle runs it (with the RSU and with the link down), and its fitted refiners place each
frame's elements (all of them where ``top_k`` is 0). Each element gives one row: its
``placement_features`` and its grade, the share of THRESHOLDS within which it lies (chamfer) of a
GT element of its class in the frame. A logistic regression per class learns the grades; only it
is fitted, every other weight is copied unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from shared.data.loader import V2IDataset
from shared.map_elements import CLASSES, MapClass, MapElement
from shared.metrics.chamfer_ap import chamfer_scores, resample_elements
from shared.model.config import Precision
from shared.model.placement_scorer import THRESHOLDS, PlacementScorer, frame_features
from shared.model.v2i_hd import V2IHD
from shared.training.checkpoint import save_with_fitted
from shared.training.refine import service_frames
from shared.training.rescore import fitting_inputs, modes_for, require_fit_sizes

L2 = 1e-3  # ridge on the standardized weights: a class with few rows keeps near the plain score


@dataclass
class PlacementRows:
    """features (R, F), classes (R,), grades (R,) in [0, 1]."""

    features: Tensor
    classes: Tensor
    grades: Tensor


def grades_of(elements: list[MapElement], gt: list[MapElement]) -> np.ndarray:
    """One frame's elements and its GT -> (E,) the share of THRESHOLDS within which each lies
    (symmetric chamfer) of the nearest GT element of its class (0 where the frame has none)."""
    out = np.zeros(len(elements))
    for cls in CLASSES:
        mine = [i for i, e in enumerate(elements) if e.cls is cls]
        truths = [g for g in gt if g.cls is cls]
        if not mine or not truths:
            continue
        distance = -chamfer_scores(resample_elements([elements[i] for i in mine]), resample_elements(truths))
        nearest = distance.min(1)[:, None]
        out[mine] = (nearest < np.asarray(THRESHOLDS)[None]).mean(1)
    return out


def collect(
    model: V2IHD, datasets: list[V2IDataset], stride: int, device: torch.device, progress: bool = True
) -> PlacementRows:
    """Every ``stride``-th train sample of each dataset, in each of ``modes_for(model)``, placed as
    the vehicle places it -> one row per kept element."""
    features, classes, grades = [], [], []
    cells = model.tile_grid() if model.reads_tiles else None
    frames = service_frames(model, datasets, stride, device, "rescore-placed", progress, cells)
    for items, gt, camera, tile in frames:
        if not items:
            continue
        frame, cues = model.placed_frame(items, camera, tile)
        x, k = frame_features(frame, cues)
        features.append(x)
        classes.append(k)
        grades.append(torch.from_numpy(grades_of([e for e, _ in frame], gt)).float())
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


def rescore_placed_checkpoint(
    checkpoint: Path,
    data_dirs: list[Path],
    out: Path,
    command: str,
    top_k: int | None = None,
    passes: int | None = None,
    crossing_passes: int | None = None,
    fill_unsure: list[MapClass] | None = None,
    steps: int = 200,
    stride: int = 2,
    precision: Precision = "bf16",
    device: str | None = None,
    progress: bool = True,
) -> dict:
    """Fit ``checkpoint``'s placement scorer on ``data_dirs`` and write checkpoint + scorer to
    ``out`` in the shipped form (atomically). top_k: the refiners place each frame's best this
    many elements, in the fit and from then on in service (0: all; None: the checkpoint's
    ``refiner.top_k``); passes, crossing_passes, fill_unsure: the strip and the crossing
    refiner's passes and ``refiner.fill_unsure``, the same way (None: the checkpoint's).
    Returns what the metadata records."""
    require_fit_sizes(steps=steps, every=stride)
    payload, model, datasets = fitting_inputs(checkpoint, data_dirs, out, "rescored", device)
    if model.refiner is None and model.crossings is None:
        raise ValueError(
            f"{checkpoint} has no fitted refiner: its scores after placement would read nothing "
            "(fit one first: v2i refine, v2i refine-crossings)"
        )
    model.set_placement(top_k, passes, crossing_passes, fill_unsure)
    placement = {"refiner": model.cfg.refiner.model_dump(mode="json")}
    placement["crossings"] = model.cfg.crossings.model_dump(mode="json")
    payload = {**payload, "config": {**payload["config"], **placement}}
    model.set_precision(precision)
    model.placement_scorer = None  # the rows are the placements with the scores they had before
    rows = collect(model, datasets, stride, next(model.parameters()).device, progress)
    scorer, losses = fit(rows, steps)
    fitted = {
        "data": [str(d) for d in data_dirs],
        "modes": modes_for(model),
        "elements": len(rows.grades),
        "top_k": model.cfg.refiner.top_k,
        "passes": model.cfg.refiner.passes,
        "crossing_passes": model.cfg.crossings.passes,
        "fill_unsure": [c.value for c in model.cfg.refiner.fill_unsure],
        "steps": steps,
        "precision": precision,
        "thresholds": list(THRESHOLDS),
        "mean_grade": round(float(rows.grades.mean()), 4),
        "bce": losses,
        "command": command,
    }
    save_with_fitted(payload, out, "placement_scorer", scorer, {"fitted": True}, fitted)
    return fitted
