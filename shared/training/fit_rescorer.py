"""Fitting the rescorer (shared/pipeline/rescorer.py), the first head ``v2i fit`` fits.

The network runs over the fitting data as in service (``fit.service_batches``). Each (instance,
class) pair is labelled a true or false positive at each threshold the way the evaluation's
greedy matching labels it when the pairs are ranked by the line-evidence score; the MLP learns
those labels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from shared.map_elements import CLASSES, MapElement
from shared.metrics.chamfer_ap import DEFAULT_THRESHOLDS, chamfer_scores, match_frame, resample_elements
from shared.pipeline.config import RescorerHead
from shared.pipeline.rescorer import Rescorer, pair_parts
from shared.training.data import forward_batch
from shared.training.fit import FitContext, service_batches


def greedy_labels(
    points: np.ndarray,
    base: np.ndarray,
    gt: list[MapElement],
    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS,
) -> np.ndarray:
    """One frame: points (N, Nv, 2) metres, base (N, K) scores, its GT -> (N, K, T) bool: whether
    each pair, drawn as its class, is a true positive at each threshold when the frame's pairs of
    that class are matched greedily in ``base`` order (shared.metrics.chamfer_ap)."""
    labels = np.zeros((*base.shape, len(thresholds)), dtype=bool)
    for k, cls in enumerate(CLASSES):
        truth = [e for e in gt if e.cls == cls]
        if not truth:
            continue
        pair = chamfer_scores(
            resample_elements([MapElement(cls, p) for p in points]), resample_elements(truth)
        )  # (N, G)
        for t, threshold in enumerate(thresholds):
            labels[:, k, t] = match_frame(pair, base[:, k], threshold)
    return labels


@dataclass
class PairRows:
    """The fit's rows, (R, S + P) features as ``pair_features`` lays them out, held compactly:
    what all K classes of an instance share once per instance (the network features are most of
    it: 3 C numbers), the class's own cues once per pair. Row r is instance r // K's part, then
    pair r's. For a paper-size network (C = 256) that is about a third of the dense memory."""

    instance: Tensor  # (R / K, S)
    per_class: Tensor  # (R, P)
    classes: int  # K

    @classmethod
    def dense(cls, features: Tensor) -> PairRows:
        """(R, F) features laid out already -> rows with no shared part."""
        return cls(features.new_zeros(len(features), 0), features, 1)

    def __len__(self) -> int:
        return len(self.per_class)

    @property
    def width(self) -> int:
        return self.instance.shape[1] + self.per_class.shape[1]

    def __getitem__(self, rows: Tensor) -> Tensor:
        """(M,) row indices -> (M, S + P) features."""
        return torch.cat([self.instance[rows // self.classes], self.per_class[rows]], 1)

    def moments(self, chunk: int = 65536) -> tuple[Tensor, Tensor]:
        """-> (mean, std) (S + P,) over all R rows, each instance counted once per class; summed
        in float64 ``chunk`` rows at a time, so no copy of the rows is made."""
        k = self.classes
        parts = [(self.instance, k), (self.per_class, 1)]
        means = [chunked_sum(x, chunk) / len(x) for x, _ in parts]
        squares = [
            weight * chunked_sum(x, chunk, centre=m) for (x, weight), m in zip(parts, means, strict=True)
        ]
        var = torch.cat(squares) / max(len(self) - 1, 1)
        return torch.cat(means).float(), var.sqrt().float()


def chunked_sum(x: Tensor, chunk: int, centre: Tensor | None = None) -> Tensor:
    """(R, F) -> (F,) float64: the column sums of x, or of (x - centre) ** 2, ``chunk`` rows at a time."""
    total = torch.zeros(x.shape[1], dtype=torch.float64)
    for start in range(0, len(x), chunk):
        part = x[start : start + chunk].double()
        total += (part if centre is None else (part - centre).square()).sum(0)
    return total


def collect(context: FitContext, head: RescorerHead, stride: int) -> tuple[PairRows, Tensor]:
    """-> (rows of R pairs, labels (R, T) float) of every pair of every ``stride``-th fitting
    sample, in each of the context's modes (``pair_parts``)."""
    network = context.network
    grid = network.cfg.ego_bev.to_grid()
    device = next(network.parameters()).device
    instance, per_class, labels = [], [], []
    batches = service_batches(
        network, context.datasets, stride, context.modes, device, "rescorer", context.progress
    )
    for batch, gts in batches:
        with torch.no_grad():
            outputs = forward_batch(network, batch)
            present = batch["rsu_present"]
            shared, own, base = pair_parts(outputs, grid, present, head.line_power, head.network_features)
        points = grid.denormalize(outputs[-1]["pred_points"].float().cpu().numpy())
        for i, token in enumerate(batch["tokens"]):
            labels.append(torch.from_numpy(greedy_labels(points[i], base[i].cpu().numpy(), gts[token])))
        instance.append(shared.cpu().flatten(0, 1))
        per_class.append(own.cpu().flatten(0, 2))
    if not labels:
        raise ValueError("no fitting sample: the datasets' train splits are empty")
    rows = PairRows(torch.cat(instance), torch.cat(per_class), own.shape[2])
    return rows, torch.stack(labels).flatten(0, 2).float()


def fit(
    rows: PairRows,
    labels: Tensor,
    hidden: int,
    steps: int,
    lr: float = 3e-3,
    batch: int = 8192,
    seed: int = 0,
    chunk: int = 65536,
) -> tuple[Rescorer, float]:
    """Fit a Rescorer to R rows of features and (R, T) labels with BCE -> (rescorer, final loss
    over all rows, computed ``chunk`` rows at a time)."""
    torch.manual_seed(seed)
    rescorer = Rescorer(hidden, rows.width)
    mean, std = rows.moments()
    rescorer.mean.copy_(mean)
    # a feature constant in the fit (the RSU flag of a vehicle-only network) keeps its scale, so
    # that another value in service moves it by its difference, not by a thousand deviations
    rescorer.std.copy_(torch.where(std < 1e-3, torch.ones_like(std), std))
    opt = torch.optim.AdamW(rescorer.parameters(), lr, weight_decay=1e-4)
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    for _ in range(steps):
        picked = torch.randint(0, len(rows), (min(batch, len(rows)),))
        loss = bce(rescorer(rows[picked]), labels[picked])
        opt.zero_grad()
        loss.backward()
        opt.step()
    rescorer.eval()
    total = 0.0
    with torch.no_grad():
        for start in range(0, len(rows), chunk):
            part = torch.arange(start, min(start + chunk, len(rows)))
            total += float(bce(rescorer(rows[part]), labels[part], reduction="sum"))
    return rescorer, total / labels.numel()


def fit_rescorer(context: FitContext) -> tuple[Rescorer, RescorerHead, dict]:
    """``v2i fit``'s first head: the rescorer, its settings and what the metadata records."""
    settings = context.cfg.rescorer
    if context.ckpt.training.get("loss", {}).get("seg", 1.0) == 0:
        raise ValueError(
            f"{context.ckpt.path}: the rescorer reads the BEV line head, which this network never trained"
        )
    rows, labels = collect(context, settings.head, settings.every)
    rescorer, loss = fit(rows, labels, settings.head.hidden, settings.steps)
    record = {
        "pairs": len(rows),
        "positive_rate": [round(float(p), 4) for p in labels.mean(0)],
        "steps": settings.steps,
        "every": settings.every,
        "precision": context.cfg.precision,
        "bce": round(loss, 5),
    }
    return rescorer, settings.head, record
