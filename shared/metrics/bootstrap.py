"""Bootstrap intervals for chamfer mAP, and for the difference between two systems on one GT.

The frames of one drive are the same map seen a few metres apart, so resampling single frames
would understate the spread of a score. The unit resampled is a group of frames: by default a
drive, the token without its trailing ``_f<frame>`` (``v2i evaluate`` writes tokens
``<intersection>_<drive>_f<frame>``); ``^(int\\d+)_`` groups by intersection. Each resample
draws as many groups as there are, with replacement, pools their frames' detections (matched
once, since matching is per frame) and recomputes the mAP; an interval is the 2.5 and 97.5
percentiles over the resamples. With a baseline both systems are scored on the same resamples
(paired), which gives the interval of their difference.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import numpy as np

from shared.map_elements import CLASSES
from shared.metrics.chamfer_ap import FrameMatches, pooled_ap

DRIVE = r"^(.+)_f\d+$"


def group_frames(tokens: Sequence[str], pattern: str = DRIVE) -> list[list[int]]:
    """Frame indices grouped by the pattern's first capture group (its whole match when it has
    none); a token the pattern does not match is a group of its own. Groups in first-seen order."""
    rx = re.compile(pattern)
    groups: dict[str, list[int]] = {}
    for i, token in enumerate(tokens):
        m = rx.search(token)
        key = token if m is None else (m.group(1) if rx.groups else m.group(0))
        groups.setdefault(key, []).append(i)
    return list(groups.values())


def interval(values: np.ndarray) -> list[float]:
    """(R,) resampled values -> [2.5th, 97.5th] percentile, rounded to 0.01."""
    return [round(float(v), 2) for v in np.percentile(values, [2.5, 97.5])]


def bootstrap(
    matches: Sequence[FrameMatches],
    num_thresholds: int,
    resamples: int = 1000,
    seed: int = 0,
    pattern: str = DRIVE,
    baseline: Sequence[FrameMatches] | None = None,
) -> dict:
    """Percentile intervals of mAP and class AP over ``resamples`` group resamples of ``matches``;
    with ``baseline`` (the other system's matches on the same GT frames, same order) also its
    mAP interval, the difference's and the share of resamples where the difference is <= 0."""
    if resamples < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    tokens = [m.token for m in matches]
    if baseline is not None and [m.token for m in baseline] != tokens:
        raise ValueError("the baseline is not matched on the same GT frames")
    groups = group_frames(tokens, pattern)
    rng = np.random.default_rng(seed)
    class_ap = np.zeros((resamples, len(CLASSES)))  # (R, K)
    base_map = np.zeros(resamples)
    for r in range(resamples):
        frames = [i for g in rng.integers(len(groups), size=len(groups)) for i in groups[g]]
        class_ap[r] = pooled_ap([matches[i] for i in frames], num_thresholds).mean(axis=1)
        if baseline is not None:
            base_map[r] = pooled_ap([baseline[i] for i in frames], num_thresholds).mean()
    mean_ap = class_ap.mean(axis=1)  # (R,)
    out: dict = {
        "resamples": resamples,
        "seed": seed,
        "group_pattern": pattern,
        "groups": len(groups),
        "frames": len(tokens),
        "mAP_ci95": interval(mean_ap),
        "classes": {c.value: {"AP_ci95": interval(class_ap[:, k])} for k, c in enumerate(CLASSES)},
    }
    if baseline is not None:
        diff = mean_ap - base_map
        out["baseline_mAP_ci95"] = interval(base_map)
        out["difference_ci95"] = interval(diff)
        out["difference_at_or_below_zero"] = round(float(np.mean(diff <= 0)), 4)
    return out
