"""Bootstrap intervals of chamfer mAP (shared.metrics.bootstrap) and `v2i score --baseline --bootstrap`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from shared.map_elements import MapClass, MapElement
from shared.metrics.bootstrap import bootstrap, group_frames
from shared.metrics.chamfer_ap import FrameVectors, evaluate, match_frames, pooled_ap
from shared.metrics.score import ScoreError, main, score_files

DIV = MapClass.DIVIDER
THRESHOLDS = (0.2, 0.5, 1.0)


def line(y: float) -> MapElement:
    return MapElement(DIV, np.array([[0.0, y], [10.0, y]]))


def drives(count: int = 6, frames: int = 3) -> list[FrameVectors]:
    """GT: ``count`` drives of ``frames`` frames, one divider each at y = drive index."""
    return [FrameVectors(f"int{d:03d}_d000_f{f:03d}", [line(d)]) for d in range(count) for f in range(frames)]


def predict(gt: list[FrameVectors], offset_of_drive: dict[int, float]) -> list[FrameVectors]:
    """Each GT divider predicted ``offset_of_drive[drive]`` metres off (score 0.9)."""
    out = []
    for frame in gt:
        y = float(frame.elements[0].points[0, 1])
        out.append(FrameVectors(frame.token, [line(y + offset_of_drive[int(y)])], np.array([0.9])))
    return out


def test_groups_are_drives_or_the_pattern_s_first_group() -> None:
    tokens = ["int000_d000_f000", "int000_d000_f001", "int000_d001_f000", "int001_d000_f000", "odd"]
    assert group_frames(tokens) == [[0, 1], [2], [3], [4]]
    assert group_frames(tokens, r"^(int\d+)_") == [[0, 1, 2], [3], [4]]
    assert group_frames(tokens, r"^int\d+") == [[0, 1, 2], [3], [4]]  # no group: the whole match


def test_pooled_ap_over_all_frames_is_evaluate() -> None:
    gt = drives()
    preds = predict(gt, {d: 0.1 * d for d in range(6)})
    matches = match_frames(preds, gt, THRESHOLDS)
    metrics = evaluate(preds, gt, THRESHOLDS)
    ap = pooled_ap(matches, len(THRESHOLDS))
    assert ap[DIV.index].tolist() == list(metrics["classes"]["divider"]["per_threshold"].values())
    assert ap.mean() == pytest.approx(metrics["mAP"])


def test_interval_spans_the_spread_between_drives_and_is_seeded() -> None:
    gt = drives()
    # three drives placed to 0.1 m (TP at every threshold), three 0.7 m off (TP at 1.0 m only)
    preds = predict(gt, {d: 0.1 if d < 3 else 0.7 for d in range(6)})
    matches = match_frames(preds, gt, THRESHOLDS)
    out = bootstrap(matches, len(THRESHOLDS), resamples=300, seed=3)
    lo, hi = out["mAP_ci95"]
    full = evaluate(preds, gt, THRESHOLDS)["mAP"]
    assert out["groups"] == 6 and out["frames"] == 18
    assert lo < full < hi and hi - lo > 5
    assert bootstrap(matches, len(THRESHOLDS), resamples=300, seed=3) == out


def test_paired_difference() -> None:
    gt = drives()
    good = match_frames(predict(gt, dict.fromkeys(range(6), 0.1)), gt, THRESHOLDS)
    # level with it on drive 0 only: a resample of drive 0 alone (1 in 6**6) would tie
    worse = match_frames(predict(gt, {d: 0.1 if d == 0 else 0.7 for d in range(6)}), gt, THRESHOLDS)
    better = bootstrap(good, len(THRESHOLDS), resamples=200, baseline=worse)
    assert better["difference_ci95"][0] > 0 and better["difference_at_or_below_zero"] == 0.0
    same = bootstrap(good, len(THRESHOLDS), resamples=200, baseline=good)
    assert same["difference_ci95"] == [0.0, 0.0] and same["difference_at_or_below_zero"] == 1.0
    with pytest.raises(ValueError, match="same GT frames"):
        bootstrap(good, len(THRESHOLDS), resamples=10, baseline=good[:-1])


def write(path: Path, frames: list[FrameVectors]) -> Path:
    out = []
    for f in frames:
        vectors = [{"cls": e.cls.value, "pts": e.points.tolist()} for e in f.elements]
        if f.scores is not None:
            for v, s in zip(vectors, f.scores, strict=True):
                v["score"] = float(s)
        out.append({"token": f.token, "vectors": vectors})
    path.write_text(json.dumps({"frames": out}))
    return path


def test_cli_compares_with_a_baseline(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    gt = drives()
    gt_path = write(tmp_path / "gt.json", gt)
    pred = write(tmp_path / "vi.json", predict(gt, dict.fromkeys(range(6), 0.1)))
    base = write(tmp_path / "v.json", predict(gt, {d: 0.1 if d % 2 else 0.7 for d in range(6)}))
    out = tmp_path / "m.json"
    argv = ["score", str(pred), str(gt_path), "--baseline", str(base), "--bootstrap", "100"]
    assert main([*argv, "--out", str(out)]) == 0
    metrics = json.loads(out.read_text())
    assert metrics["baseline"]["file"] == str(base)
    assert metrics["baseline"]["difference"] == pytest.approx(metrics["mAP"] - metrics["baseline"]["mAP"])
    assert metrics["bootstrap"]["resamples"] == 100 and metrics["bootstrap"]["groups"] == 6
    printed = capsys.readouterr().out
    assert "95% interval" in printed and f"baseline {base}" in printed


def test_bad_options_and_baselines_name_what_is_wrong(tmp_path: Path) -> None:
    gt = drives()
    gt_path = write(tmp_path / "gt.json", gt)
    pred = write(tmp_path / "p.json", predict(gt, dict.fromkeys(range(6), 0.1)))
    stranger = write(tmp_path / "b.json", [FrameVectors("elsewhere_f000", [line(0)], np.array([0.5]))])
    with pytest.raises(ScoreError, match=r"^--group: '\(' is not a regular expression"):
        score_files(pred, gt_path, resamples=10, group="(")
    with pytest.raises(ScoreError, match=r"^--group: 'zzz\(x\)' matches no frame token of .*gt.json"):
        score_files(pred, gt_path, resamples=10, group="zzz(x)")
    with pytest.raises(ScoreError, match="resamples must be >= 0"):
        score_files(pred, gt_path, resamples=-1)
    with pytest.raises(ScoreError, match=rf"^{stranger}: prediction token 'elsewhere_f000'"):
        score_files(pred, gt_path, baseline_path=stranger)
