"""Chamfer-distance average precision for vectorized HD maps, as the MapTR protocol computes it.

Every GT and predicted element is resampled to ``num_points`` (100) points evenly spaced by
arc length. An open polyline (divider, stop_line) is sampled at ``np.linspace(0, L, num_points)``
along its vertices: both end points included, L/(num_points-1) apart. A ring (ped_crossing,
stored with or without its closing vertex; both give the same samples) follows ``ring_sampling``:

- ``"maptr"`` (the default; what MapTR's evaluation does with a polygon's exterior coordinates):
  the ring is the line through its vertices and back to the first one, sampled like an open
  polyline, so the start vertex is both the first and the last sample and samples are
  L/(num_points-1) apart along the perimeter L.
- ``"distinct"``: the ring is walked once around from vertex 0, closing edge included, giving
  num_points distinct samples L/num_points apart (``shared.map_elements.resample``).

The pair score is the negative symmetric chamfer distance ``-(mean_pred->gt + mean_gt->pred) / 2``
in metres. Per frame and class, predictions are visited by descending confidence; each takes its
single best-scoring GT and is a TP when that score >= -threshold and the GT is still free,
otherwise a FP (there is no fallback to the second-best GT). Detections of all frames are pooled
per class, sorted by confidence (stable) and scored by the VOC all-point AP; class AP is the mean
over thresholds and mAP the mean over the three classes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.spatial.distance import cdist

from shared.map_elements import CLASSES, MapClass, MapElement, drop_closing_vertex, resample

NUM_POINTS = 100
RingSampling = Literal["maptr", "distinct"]
RING_SAMPLINGS: tuple[str, ...] = ("maptr", "distinct")
RING_SAMPLING: RingSampling = "maptr"  # the default: MapTR's
DEFAULT_THRESHOLDS: tuple[float, ...] = (0.2, 0.5, 1.0)
_CDIST_BUDGET = 4_000_000  # distance-matrix entries held at once by chamfer_scores


@dataclass(frozen=True)
class FrameVectors:
    """One frame's map: ``elements`` (E) and, for predictions, their confidences ``scores`` (E,)."""

    token: str
    elements: list[MapElement]
    scores: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        if self.scores is not None:
            scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
            if len(scores) != len(self.elements):
                raise ValueError(
                    f"frame {self.token!r}: {len(scores)} scores for {len(self.elements)} elements"
                )
            object.__setattr__(self, "scores", scores)


def threshold_key(threshold: float) -> str:
    """The key a threshold has in result dicts: 0.2 -> "0.2", 1 -> "1.0"."""
    return str(float(threshold))


def check_ring_sampling(ring_sampling: str) -> None:
    """Raise ValueError unless ``ring_sampling`` is one of RING_SAMPLINGS."""
    if ring_sampling not in RING_SAMPLINGS:
        raise ValueError(f"ring_sampling must be one of {', '.join(RING_SAMPLINGS)}, got {ring_sampling!r}")


def sample_line(points: np.ndarray, num_points: int) -> np.ndarray:
    """(M, 2) vertices of an open line -> (num_points, 2) at ``np.linspace(0, L, num_points)`` of
    arc length along them (both end points kept; a line of length 0 repeats its first point)."""
    pts = np.asarray(points, dtype=np.float64)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    if arc[-1] <= 0:
        return np.repeat(pts[:1], num_points, axis=0)
    targets = np.linspace(0.0, arc[-1], num_points)
    return np.stack([np.interp(targets, arc, pts[:, 0]), np.interp(targets, arc, pts[:, 1])], axis=1)


def sample_element(
    element: MapElement, num_points: int = NUM_POINTS, ring_sampling: RingSampling = RING_SAMPLING
) -> np.ndarray:
    """One element -> (num_points, 2) arc-length samples of its x, y (see the module docstring)."""
    check_ring_sampling(ring_sampling)
    pts = element.points[:, :2]
    if element.closed and ring_sampling == "distinct":
        return resample(pts, num_points, True)
    if element.closed:  # "maptr": the ring's vertices, its first one again at the end, as a line
        ring = drop_closing_vertex(pts)  # stored with or without its closing vertex: the same ring
        pts = np.concatenate([ring, ring[:1]])
    return sample_line(pts, num_points)


def resample_elements(
    elements: Sequence[MapElement],
    num_points: int = NUM_POINTS,
    ring_sampling: RingSampling = RING_SAMPLING,
) -> np.ndarray:
    """E elements -> (E, num_points, 2) arc-length resampled x, y (rings per ``ring_sampling``)."""
    check_ring_sampling(ring_sampling)
    if not elements:
        return np.zeros((0, num_points, 2))
    return np.stack([sample_element(e, num_points, ring_sampling) for e in elements])


def chamfer_scores(preds: np.ndarray, gts: np.ndarray) -> np.ndarray:
    """(P, N, 2) predictions, (G, M, 2) GT -> (P, G) pair scores -(d_pred->gt + d_gt->pred) / 2.

    d_a->b is the mean over a's points of the distance to the nearest point of b. Scores are
    <= 0; 0 means identical point sets. Predictions are processed in chunks to bound memory.
    """
    preds = np.asarray(preds, dtype=np.float64)
    gts = np.asarray(gts, dtype=np.float64)
    num_p, num_g = len(preds), len(gts)
    out = np.zeros((num_p, num_g))
    if num_p == 0 or num_g == 0:
        return out
    n, m = preds.shape[1], gts.shape[1]
    flat_gts = gts.reshape(-1, 2)
    chunk = max(1, _CDIST_BUDGET // (n * num_g * m))
    for start in range(0, num_p, chunk):
        block = preds[start : start + chunk]
        d = cdist(block.reshape(-1, 2), flat_gts).reshape(len(block), n, num_g, m)
        pred_to_gt = d.min(axis=3).mean(axis=1)  # (p, G)
        gt_to_pred = d.min(axis=1).mean(axis=2)  # (p, G)
        out[start : start + chunk] = -(pred_to_gt + gt_to_pred) / 2.0
    return out


def match_frame(pair_scores: np.ndarray, confidences: np.ndarray, threshold: float) -> np.ndarray:
    """Greedy MapTR matching of one frame and class -> (P,) bool TP flags in the input order.

    pair_scores: (P, G) from ``chamfer_scores``; confidences: (P,). Predictions are visited by
    descending confidence (stable); each looks only at its best GT (highest pair score, first on
    ties) and is a TP iff that score >= -threshold and the GT is not yet taken.
    """
    pair_scores = np.asarray(pair_scores, dtype=np.float64)
    confidences = np.asarray(confidences, dtype=np.float64).reshape(-1)
    num_p = len(confidences)
    tp = np.zeros(num_p, dtype=bool)
    if num_p == 0 or pair_scores.shape[1] == 0:
        return tp
    best_gt = pair_scores.argmax(axis=1)
    best_score = pair_scores[np.arange(num_p), best_gt]
    taken = np.zeros(pair_scores.shape[1], dtype=bool)
    for i in np.argsort(-confidences, kind="stable"):
        if best_score[i] >= -threshold and not taken[best_gt[i]]:
            taken[best_gt[i]] = True
            tp[i] = True
    return tp


def average_precision(tp_flags: np.ndarray, scores: np.ndarray, num_gt: int) -> float:
    """VOC all-point AP in [0, 1] of detections (D,) TP flags with (D,) confidences.

    Detections are ranked by descending confidence (stable); recall = TP / num_gt; AP is the
    area under the monotone (right-to-left running max) precision envelope. 0 when num_gt == 0.
    """
    tp_flags = np.asarray(tp_flags, dtype=bool).reshape(-1)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(tp_flags) != len(scores):
        raise ValueError(f"{len(tp_flags)} TP flags for {len(scores)} scores")
    if num_gt <= 0 or len(scores) == 0:
        return 0.0
    ranked = tp_flags[np.argsort(-scores, kind="stable")]
    tp = np.cumsum(ranked)
    fp = np.cumsum(~ranked)
    recall = tp / float(num_gt)
    precision = tp / np.maximum(tp + fp, np.finfo(np.float64).eps)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))


def _by_class(elements: Sequence[MapElement], scores: np.ndarray | None) -> dict[MapClass, tuple]:
    """Split a frame into {class: (elements, (k,) confidences or None)}."""
    out: dict[MapClass, tuple] = {}
    for cls in CLASSES:
        idx = [i for i, e in enumerate(elements) if e.cls is cls]
        out[cls] = ([elements[i] for i in idx], None if scores is None else scores[idx])
    return out


def _index_frames(frames: Sequence[FrameVectors], what: str) -> dict[str, FrameVectors]:
    index: dict[str, FrameVectors] = {}
    for frame in frames:
        if frame.token in index:
            raise ValueError(f"duplicated {what} token {frame.token!r}")
        index[frame.token] = frame
    return index


@dataclass(frozen=True)
class FrameMatches:
    """One GT frame's detections, matched: per class (K), the confidences (P,), their TP flags at
    each threshold (T, P) and the number of GT elements. ``pooled_ap`` pools any list of them."""

    token: str
    conf: list[np.ndarray]
    tp: list[np.ndarray]
    num_gt: list[int]


def match_frames(
    pred_frames: Sequence[FrameVectors],
    gt_frames: Sequence[FrameVectors],
    thresholds: Sequence[float],
    num_points: int = NUM_POINTS,
    ring_sampling: RingSampling = RING_SAMPLING,
) -> list[FrameMatches]:
    """Greedy-match every GT frame's predictions at every threshold -> one FrameMatches per GT
    frame, in GT frame order (a GT frame without a prediction frame has no detections).
    Elements are resampled by ``resample_elements(..., num_points, ring_sampling)``."""
    check_ring_sampling(ring_sampling)
    gt_index = _index_frames(gt_frames, "GT")
    pred_index = _index_frames(pred_frames, "prediction")
    for token, frame in pred_index.items():
        if token not in gt_index:
            raise ValueError(f"prediction token {token!r} is not in the GT")
        if frame.scores is None:
            raise ValueError(f"prediction frame {token!r} has no scores")
    out = []
    for token, gt_frame in gt_index.items():
        gt_split = _by_class(gt_frame.elements, None)
        pred_frame = pred_index.get(token)
        pred_split = _by_class(pred_frame.elements, pred_frame.scores) if pred_frame else None
        conf, tp, num_gt = [], [], []
        for cls in CLASSES:
            gt_elems = gt_split[cls][0]
            num_gt.append(len(gt_elems))
            if pred_split is None or not pred_split[cls][0]:
                conf.append(np.zeros(0))
                tp.append(np.zeros((len(thresholds), 0), dtype=bool))
                continue
            pred_elems, pred_conf = pred_split[cls]
            pair = chamfer_scores(
                resample_elements(pred_elems, num_points, ring_sampling),
                resample_elements(gt_elems, num_points, ring_sampling),
            )
            conf.append(pred_conf)
            tp.append(np.stack([match_frame(pair, pred_conf, t) for t in thresholds]))
        out.append(FrameMatches(token, conf, tp, num_gt))
    return out


def pooled_ap(matches: Sequence[FrameMatches], num_thresholds: int) -> np.ndarray:
    """Detections pooled over ``matches`` (a frame listed twice counts twice) -> (K, T) AP in
    percent, per class and threshold; a class without GT gets 0."""
    out = np.zeros((len(CLASSES), num_thresholds))
    for k in range(len(CLASSES)):
        num_gt = sum(m.num_gt[k] for m in matches)
        if num_gt == 0 or not matches:
            continue
        conf = np.concatenate([m.conf[k] for m in matches])
        tp = np.concatenate([m.tp[k] for m in matches], axis=1)  # (T, D)
        for t in range(num_thresholds):
            out[k, t] = 100.0 * average_precision(tp[t], conf, num_gt)
    return out


def evaluate(
    pred_frames: Sequence[FrameVectors],
    gt_frames: Sequence[FrameVectors],
    thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
    num_points: int = NUM_POINTS,
    ring_sampling: RingSampling = RING_SAMPLING,
) -> dict:
    """Chamfer AP of predictions against GT; AP values are percentages (0-100, as papers report).

    Every prediction frame needs ``scores`` and a token present in ``gt_frames``; GT frames
    without a prediction frame count with all their GT missed. Detections are pooled over frames
    in GT frame order, then ranked stably by confidence. Returns::

        {"mAP": float, "mAP_per_threshold": {"0.2": float, ...}, "thresholds": [float, ...],
         "classes": {name: {"AP": float, "per_threshold": {"0.2": float, ...}, "num_gt": int,
                            "num_pred": int, "no_gt": bool}},
         "classes_without_gt": [name, ...], "frames": int}

    A class without any GT gets AP 0 (still averaged into mAP) and ``no_gt`` True. Rings are
    sampled per ``ring_sampling`` ("maptr", the default, or "distinct"; see the module docstring).
    """
    thresholds = [float(t) for t in thresholds]
    if not thresholds or any(not np.isfinite(t) or t <= 0 for t in thresholds):
        raise ValueError(f"thresholds must be a non-empty list of positive numbers, got {thresholds}")
    return summarize(match_frames(pred_frames, gt_frames, thresholds, num_points, ring_sampling), thresholds)


def summarize(matches: Sequence[FrameMatches], thresholds: Sequence[float]) -> dict:
    """The ``evaluate`` metrics dict of frames already matched at ``thresholds``."""
    thresholds = [float(t) for t in thresholds]
    ap = pooled_ap(matches, len(thresholds))  # (K, T)
    keys = [threshold_key(t) for t in thresholds]
    classes: dict[str, dict] = {}
    for k, cls in enumerate(CLASSES):
        num_gt = sum(m.num_gt[k] for m in matches)
        classes[cls.value] = {
            "AP": float(np.mean(ap[k])),
            "per_threshold": {key: float(v) for key, v in zip(keys, ap[k], strict=True)},
            "num_gt": int(num_gt),
            "num_pred": int(sum(len(m.conf[k]) for m in matches)),
            "no_gt": num_gt == 0,
        }
    return {
        "mAP": float(np.mean([c["AP"] for c in classes.values()])),
        "mAP_per_threshold": {key: float(np.mean(ap[:, t])) for t, key in enumerate(keys)},
        "thresholds": thresholds,
        "classes": classes,
        "classes_without_gt": [name for name, c in classes.items() if c["no_gt"]],
        "frames": len(matches),
    }
