"""The error benchmark: nearest-prediction distances and the ideal-shape fits."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks.bench_errors import (
    area,
    crossing_shape,
    distance_summary,
    fitted,
    main,
    nearest_distances,
    oracle_ranked,
    score_rank_correlation,
)
from shared.map_elements import MapClass, MapElement
from shared.metrics.chamfer_ap import FrameVectors, evaluate

RECT = np.array([[20.0, -5.0], [20.0, 5.0], [23.0, 5.0], [23.0, -5.0]])


def test_nearest_distance_is_zero_for_an_exact_prediction_and_counts_misses() -> None:
    line = MapElement(MapClass.STOP_LINE, [[15.0, -3.0], [15.0, 3.0]])
    far = MapElement(MapClass.STOP_LINE, [[15.0, -3.0 + 10.0], [15.0, 3.0 + 10.0]])
    gt = [FrameVectors("a", [line]), FrameVectors("b", [line])]
    preds = [FrameVectors("a", [far, line], np.array([0.9, 0.1]))]  # "b" has no prediction
    rows = nearest_distances(preds, gt, MapClass.STOP_LINE)
    assert rows[0][0] < 1e-9 and rows[0][2] is line  # the nearest, whatever its confidence
    assert rows[1][0] == np.inf and rows[1][2] is None
    summary = distance_summary(rows)  # the miss is counted, not averaged in as infinity
    assert summary["gt_without_prediction"] == 1 and summary["nearest_chamfer_m"]["p50"] == 0.0
    assert summary["share_within_m"]["0.2"] == 0.5


def test_fits_straighten_stop_lines_and_square_off_crossings() -> None:
    rng = np.random.default_rng(0)
    x = np.full(10, 15.0) + rng.normal(0, 0.3, 10)
    bent = MapElement(MapClass.STOP_LINE, np.stack([x, np.linspace(-3, 3, 10)], 1))
    straight = fitted(bent).points
    assert np.allclose(straight[:, 0], straight[0, 0], atol=0.2)  # one line along y
    assert np.ptp(straight[:, 0]) < 0.2 < np.ptp(x)
    wobbly = MapElement(MapClass.PED_CROSSING, np.r_[RECT, [[21.5, 5.3]]])
    box = fitted(wobbly)
    assert len(box.points) == 4 and np.isclose(area(box), 3.0 * 10.3, atol=0.05)  # the box around it
    divider = MapElement(MapClass.DIVIDER, [[0.0, 0.0], [5.0, 1.0], [10.0, 0.0]])
    assert fitted(divider) is divider


def test_crossing_shape_reports_offset_and_area_ratio() -> None:
    gt = MapElement(MapClass.PED_CROSSING, RECT)
    half = MapElement(MapClass.PED_CROSSING, RECT * [1.0, 0.5] + [2.0, 0.0])  # half as wide, 2 m on
    shape = crossing_shape([(1.0, gt, half)])
    assert shape["centroid_offset_m_median"] == 2.0 and shape["area_ratio_median"] == 0.5


def test_oracle_ranking_puts_the_closest_prediction_first() -> None:
    line = MapElement(MapClass.STOP_LINE, [[15.0, -3.0], [15.0, 3.0]])
    near = MapElement(MapClass.STOP_LINE, [[15.3, -3.0], [15.3, 3.0]])  # 0.3 m off
    far = MapElement(MapClass.STOP_LINE, [[18.0, -3.0], [18.0, 3.0]])
    stray = MapElement(MapClass.PED_CROSSING, RECT)  # no GT crossing in the frame
    gt = [FrameVectors("a", [line])]
    preds = [FrameVectors("a", [far, near, stray], np.array([0.9, 0.2, 0.5]))]
    (ranked,) = oracle_ranked(preds, gt)
    np.testing.assert_allclose(ranked.scores[:2], [-3.0, -0.3], atol=1e-6)
    assert ranked.scores[2] == -np.inf
    # the confident far line is a false positive ranked before the near one: AP 50 -> 100
    assert evaluate(preds, gt, thresholds=[0.5])["classes"]["stop_line"]["AP"] == 50.0
    assert evaluate([ranked], gt, thresholds=[0.5])["classes"]["stop_line"]["AP"] == 100.0
    # the confidences rank the two lines the wrong way round; the stray crossing has no GT
    assert score_rank_correlation(preds, [ranked], MapClass.STOP_LINE) is None  # two is too few
    third = MapElement(MapClass.STOP_LINE, [[16.0, -3.0], [16.0, 3.0]])  # 1 m off
    more = [FrameVectors("a", [far, near, third], np.array([0.9, 0.2, 0.5]))]  # exactly reversed
    assert score_rank_correlation(more, oracle_ranked(more, gt), MapClass.STOP_LINE) == -1.0
    right = [FrameVectors("a", [far, near, third], np.array([0.1, 0.9, 0.5]))]
    assert score_rank_correlation(right, oracle_ranked(right, gt), MapClass.STOP_LINE) == 1.0
    assert score_rank_correlation(more, oracle_ranked(more, gt), MapClass.PED_CROSSING) is None


def test_a_bad_file_gets_one_line_naming_it(tmp_path, monkeypatch) -> None:
    bad = tmp_path / "pred.json"
    vector = {"cls": "lane", "pts": [[0, 0], [1, 1]], "score": 1}
    bad.write_text(json.dumps({"frames": [{"token": "a", "vectors": [vector]}]}))
    gt = tmp_path / "gt.json"
    gt.write_text('{"frames": [{"token": "a", "vectors": []}]}')
    monkeypatch.setattr("sys.argv", ["bench_errors", str(bad), str(gt)])
    where = r"pred.json: frames\[0\].vectors\[0\].cls: unknown class 'lane'"
    with pytest.raises(SystemExit, match=where):
        main()
