"""Where a vector map's AP goes: how far each GT element is from the nearest prediction of its
class, and whether the error is point noise or misplacement.

    python -m benchmarks.bench_errors PRED.json GT.json [--record errors]

PRED / GT are the files `v2i evaluate` writes (predictions.json, gt.json; the `v2i score`
format). It prints and records, per class:
- the symmetric chamfer distance from each GT element to its nearest prediction of that class
  (any confidence), as percentiles, by how far ahead of the vehicle the element lies;
- for crossings, that nearest prediction's centroid offset and its area over the GT's;
- the AP after fitting every prediction to its class's ideal shape (stop line: a straight
  segment, crossing: its minimum-area rectangle; dividers unchanged), next to the raw AP. If the
  fits raise AP the error is point noise; if not, it is place and extent;
- the AP with every prediction's confidence replaced by minus its chamfer distance to the
  nearest GT of its class (the same shapes, ranked as a perfect score would rank them): how much
  AP the confidences lose; and the Spearman correlation between the confidences and those
  distances' negatives (1: the scores rank exactly by placement).
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
from scipy.stats import spearmanr

from benchmarks.common import record
from shared.map_elements import MapClass, MapElement
from shared.metrics.chamfer_ap import FrameVectors, chamfer_scores, evaluate, resample_elements
from shared.metrics.score import ScoreError, load_frames

AHEAD_BANDS_M = ((-30.0, -10.0), (-10.0, 10.0), (10.0, 30.0))  # ego x of an element's centroid


def nearest_distances(preds: list[FrameVectors], gts: list[FrameVectors], cls: MapClass) -> list[tuple]:
    """For each GT element of ``cls``: (chamfer m to the nearest prediction of cls, GT element,
    that prediction or None)."""
    by_token = {f.token: f for f in preds}
    rows = []
    for frame in gts:
        gt = [e for e in frame.elements if e.cls == cls]
        pred = by_token.get(frame.token)
        cand = [e for e in pred.elements if e.cls == cls] if pred else []
        if not gt:
            continue
        if not cand:
            rows += [(np.inf, g, None) for g in gt]
            continue
        dist = -chamfer_scores(resample_elements(cand), resample_elements(gt))  # (P, G)
        for j, g in enumerate(gt):
            i = int(dist[:, j].argmin())
            rows.append((float(dist[i, j]), g, cand[i]))
    return rows


def distance_summary(rows: list[tuple]) -> dict:
    d = np.array([r[0] for r in rows])
    ahead = np.array([r[1].points[:, 0].mean() for r in rows])
    seen = d[np.isfinite(d)]  # a GT element in a frame without a prediction of its class has none
    out = {
        "gt": len(rows),
        "gt_without_prediction": int(len(d) - len(seen)),
        "nearest_chamfer_m": {
            f"p{q}": round(float(np.percentile(seen, q)), 3) if len(seen) else None for q in (10, 25, 50, 75)
        },
        "share_within_m": {str(t): round(float((d < t).mean()), 3) for t in (0.2, 0.5, 1.0)},
        "by_ahead_m": {},
    }
    for lo, hi in AHEAD_BANDS_M:
        m = (ahead >= lo) & (ahead < hi)
        if m.any():
            out["by_ahead_m"][f"{lo:g}..{hi:g}"] = {
                "gt": int(m.sum()),
                "median_m": round(float(np.median(d[m])), 3) if np.isfinite(d[m]).all() else None,
                "within_1m": round(float((d[m] < 1.0).mean()), 3),
            }
    return out


def crossing_shape(rows: list[tuple]) -> dict:
    """Centroid offset (m) and area ratio of the nearest predicted crossing to each GT crossing."""
    found = [(g, p) for _, g, p in rows if p is not None]
    offset = [np.linalg.norm(p.points[:, :2].mean(0) - g.points[:, :2].mean(0)) for g, p in found]
    ratio = [area(p) / max(area(g), 1e-6) for g, p in found]
    return {
        "centroid_offset_m_median": round(float(np.median(offset)), 3),
        "area_ratio_median": round(float(np.median(ratio)), 3),
    }


def area(e: MapElement) -> float:
    return float(cv2.contourArea(e.points[:, :2].astype(np.float32)))


def fitted(e: MapElement) -> MapElement:
    """The element fitted to its class's ideal shape: a stop line to the straight segment along
    its principal axis, a crossing to its minimum-area rectangle; a divider as it is."""
    pts = e.points[:, :2]
    if e.cls == MapClass.STOP_LINE:
        centre = pts.mean(0)
        axis = np.linalg.svd(pts - centre)[2][0]
        t = (pts - centre) @ axis
        return MapElement(e.cls, centre + np.linspace(t[0], t[-1], len(pts))[:, None] * axis)
    if e.cls == MapClass.PED_CROSSING:
        return MapElement(e.cls, cv2.boxPoints(cv2.minAreaRect(pts.astype(np.float32))).astype(np.float64))
    return e


def oracle_ranked(preds: list[FrameVectors], gts: list[FrameVectors]) -> list[FrameVectors]:
    """The predictions with each confidence replaced by -(chamfer m to the nearest GT of its
    class in its frame); -inf where the frame has no GT of that class."""
    by_token = {f.token: f for f in gts}
    out = []
    for frame in preds:
        scores = np.full(len(frame.elements), -np.inf)
        gt = by_token.get(frame.token)
        for cls in MapClass:
            mine = [i for i, e in enumerate(frame.elements) if e.cls == cls]
            theirs = [e for e in gt.elements if e.cls == cls] if gt else []
            if mine and theirs:
                pair = chamfer_scores(
                    resample_elements([frame.elements[i] for i in mine]), resample_elements(theirs)
                )
                scores[mine] = pair.max(axis=1)  # pair scores are minus the chamfer distance
        out.append(FrameVectors(frame.token, frame.elements, scores))
    return out


def score_rank_correlation(
    preds: list[FrameVectors], ranked: list[FrameVectors], cls: MapClass
) -> float | None:
    """Spearman correlation of ``cls`` predictions' confidences with their oracle scores
    (``oracle_ranked``), over predictions in frames with a GT of their class; None below 3."""
    ours, truth = [], []
    for frame, oracle in zip(preds, ranked, strict=True):
        for e, s, o in zip(frame.elements, frame.scores, oracle.scores, strict=True):
            if e.cls == cls and np.isfinite(o):
                ours.append(s)
                truth.append(o)
    return round(float(spearmanr(ours, truth)[0]), 3) if len(ours) >= 3 else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pred", help="predictions JSON (v2i evaluate's predictions.json)")
    parser.add_argument("gt", help="ground-truth JSON (v2i evaluate's gt.json)")
    parser.add_argument("--record", default="errors", help="results/<name>.json to write")
    args = parser.parse_args()
    try:
        preds, gts = load_frames(args.pred, "prediction"), load_frames(args.gt, "gt")
    except ScoreError as exc:
        raise SystemExit(f"error: {exc}") from None
    raw = evaluate(preds, gts)
    fits = evaluate([FrameVectors(f.token, [fitted(e) for e in f.elements], f.scores) for f in preds], gts)
    ranked = oracle_ranked(preds, gts)
    oracle = evaluate(ranked, gts)
    classes = {}
    for cls in MapClass:
        rows = nearest_distances(preds, gts, cls)
        if not rows:
            continue
        entry = distance_summary(rows)
        if cls == MapClass.PED_CROSSING:
            entry["nearest_prediction_shape"] = crossing_shape(rows)
        entry["AP_raw"] = round(raw["classes"][cls.value]["AP"], 2)
        entry["AP_shape_fitted"] = round(fits["classes"][cls.value]["AP"], 2)
        entry["AP_oracle_ranked"] = round(oracle["classes"][cls.value]["AP"], 2)
        entry["score_chamfer_spearman"] = score_rank_correlation(preds, ranked, cls)
        classes[cls.value] = entry
        print(
            f"{cls.value:<13} GT {entry['gt']:5d}  nearest prediction p50 "
            f"{entry['nearest_chamfer_m']['p50']:.2f} m, within 1 m {entry['share_within_m']['1.0']:.0%}  "
            f"AP raw {entry['AP_raw']:.2f} / shape-fitted {entry['AP_shape_fitted']:.2f} / "
            f"oracle-ranked {entry['AP_oracle_ranked']:.2f}"
        )
    print(f"mAP raw {raw['mAP']:.2f} / shape-fitted {fits['mAP']:.2f} / oracle-ranked {oracle['mAP']:.2f}")
    result = {
        "predictions": args.pred,
        "gt": args.gt,
        "mAP_raw": round(raw["mAP"], 2),
        "mAP_shape_fitted": round(fits["mAP"], 2),
        "mAP_oracle_ranked": round(oracle["mAP"], 2),
        "classes": classes,
    }
    print(f"recorded {record(args.record, result)}")


if __name__ == "__main__":
    main()
