"""Ring (ped_crossing) resampling as MapTR's evaluation does it ("maptr", the default) or as
distinct points once around ("distinct"), through chamfer_ap and the ``v2i score`` CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import LineString

from shared.map_elements import MapClass, MapElement, resample
from shared.metrics.chamfer_ap import (
    RING_SAMPLING,
    FrameVectors,
    chamfer_scores,
    evaluate,
    match_frames,
    resample_elements,
)
from shared.metrics.score import ScoreError, main, score_files

DIV, PED = MapClass.DIVIDER, MapClass.PED_CROSSING
UNIT = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])  # counter-clockwise, perimeter 4
UNIT_FROM_11 = np.array([[1.0, 1.0], [0.0, 1.0], [0.0, 0.0], [1.0, 0.0]])  # the same ring from (1, 1)


def ring(points: np.ndarray) -> MapElement:
    return MapElement(PED, points)


def test_default_is_maptr() -> None:
    assert RING_SAMPLING == "maptr"
    assert np.array_equal(resample_elements([ring(UNIT)], 5), resample_elements([ring(UNIT)], 5, "maptr"))


def test_unit_square_samples_by_hand() -> None:
    # maptr: the line (0,0)-(1,0)-(1,1)-(0,1)-(0,0) of length 4 at linspace(0, 4, 5) = 0, 1, 2, 3, 4
    expected = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.0, 0.0]])
    assert np.array_equal(resample_elements([ring(UNIT)], 5, "maptr")[0], expected)
    # distinct: 4 points once around, 4/4 = 1 apart from vertex 0: the vertices
    assert np.array_equal(resample_elements([ring(UNIT)], 4, "distinct")[0], UNIT)
    # maptr with 4 points: linspace(0, 4, 4) = 0, 4/3, 8/3, 4 -> (0,0), (1,1/3), (1/3,1), (0,0)
    got = resample_elements([ring(UNIT)], 4, "maptr")[0]
    assert got == pytest.approx(np.array([[0.0, 0.0], [1.0, 1 / 3], [1 / 3, 1.0], [0.0, 0.0]]), abs=1e-15)


@pytest.mark.parametrize("sampling", ["maptr", "distinct"])
def test_ring_with_or_without_closing_vertex_same_samples(sampling: str) -> None:
    closed = np.vstack([UNIT, UNIT[:1]])
    for n in (4, 5, 100):
        a = resample_elements([ring(UNIT)], n, sampling)
        b = resample_elements([ring(closed)], n, sampling)
        assert np.array_equal(a, b), (sampling, n)


def test_maptr_samples_are_shapely_interpolate_of_the_closed_exterior() -> None:
    """What MapTR's get_cls_results does to a GT ring: LineString of the exterior coordinates (first
    vertex repeated at the end), interpolated at np.linspace(0, length, num_sample)."""
    pts = np.array([[2.0, -1.0], [7.5, 0.5], [6.0, 4.0], [1.0, 3.2]])
    closed = np.vstack([pts, pts[:1]])
    line = LineString(closed)
    expected = np.array([line.interpolate(d).coords[0] for d in np.linspace(0, line.length, 100)])
    assert resample_elements([ring(pts)], 100)[0] == pytest.approx(expected, abs=1e-12)
    assert resample_elements([ring(closed)], 100)[0] == pytest.approx(expected, abs=1e-12)
    # the start vertex is the first and the last sample; neighbours are L/99 apart along the ring
    got = resample_elements([ring(pts)], 100)[0]
    assert np.array_equal(got[0], pts[0]) and np.array_equal(got[-1], pts[0])
    distinct = resample_elements([ring(pts)], 100, "distinct")[0]
    assert len(np.unique(distinct, axis=0)) == 100


@pytest.mark.parametrize("sampling", ["maptr", "distinct"])
def test_open_line_samples_unchanged(sampling: str) -> None:
    pts = np.array([[0.0, 0.0], [3.0, 1.0], [7.0, -2.0], [9.0, 0.5]])
    got = resample_elements([MapElement(DIV, pts)], 100, sampling)[0]
    assert np.array_equal(got, resample(pts, 100, False))
    # a straight 10 m line at 5 points: x = 0, 2.5, 5, 7.5, 10 (both ends kept, 10/4 apart)
    line = np.array([[0.0, 0.0], [4.0, 0.0], [10.0, 0.0]])
    got = resample_elements([MapElement(DIV, line)], 5, sampling)[0]
    assert np.array_equal(got, np.array([[0.0, 0.0], [2.5, 0.0], [5.0, 0.0], [7.5, 0.0], [10.0, 0.0]]))


def test_chamfer_between_two_rings_by_hand() -> None:
    """The unit square against itself started at (1, 1), at 4 points.

    distinct: both give the four vertices -> chamfer 0.
    maptr: GT (0,0), (1,1/3), (1/3,1), (0,0); prediction (1,1), (0,2/3), (2/3,0), (1,1).
    pred -> GT nearest: (1,1) -> (1,1/3) or (1/3,1): 2/3 (twice); (0,2/3) -> (1/3,1): sqrt(2)/3;
    (2/3,0) -> (1,1/3): sqrt(2)/3; mean (4/3 + 2 sqrt(2)/3) / 4 = (2 + sqrt(2)) / 6. GT -> pred is
    the same by the half-turn about (1/2, 1/2) that swaps the two sets. Score -(2 + sqrt(2)) / 6
    = -0.569..., a FP at 0.5 m where "distinct" has a TP.
    """
    gt, pred = [ring(UNIT)], [ring(UNIT_FROM_11)]
    maptr = chamfer_scores(resample_elements(pred, 4, "maptr"), resample_elements(gt, 4, "maptr"))
    distinct = chamfer_scores(resample_elements(pred, 4, "distinct"), resample_elements(gt, 4, "distinct"))
    assert maptr[0, 0] == pytest.approx(-(2 + np.sqrt(2)) / 6, abs=1e-12)
    assert distinct[0, 0] == pytest.approx(0.0, abs=1e-12)
    preds = [FrameVectors("f", pred, np.array([0.9]))]
    gts = [FrameVectors("f", gt)]
    by_maptr = evaluate(preds, gts, thresholds=[0.5], num_points=4)
    by_distinct = evaluate(preds, gts, thresholds=[0.5], num_points=4, ring_sampling="distinct")
    assert by_maptr["classes"]["ped_crossing"]["AP"] == 0.0
    assert by_distinct["classes"]["ped_crossing"]["AP"] == pytest.approx(100.0)
    assert evaluate(preds, gts, thresholds=[0.5], num_points=4) == by_maptr  # the default
    tp = match_frames(preds, gts, [0.5, 1.0], num_points=4)[0].tp[PED.index]
    assert tp.tolist() == [[False], [True]]  # 0.569 m: over 0.5, under 1.0


def test_unknown_ring_sampling_rejected() -> None:
    with pytest.raises(ValueError, match="ring_sampling"):
        resample_elements([ring(UNIT)], 4, "once")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="ring_sampling"):
        evaluate([], [FrameVectors("f", [])], ring_sampling="once")  # type: ignore[arg-type]


# --- v2i score ------------------------------------------------------------------------------------------


def write(path: Path, frames: list[dict]) -> Path:
    path.write_text(json.dumps({"frames": frames}))
    return path


@pytest.fixture
def ring_files(tmp_path: Path) -> tuple[Path, Path]:
    gt = [{"token": "t0", "vectors": [{"cls": "ped_crossing", "pts": UNIT.tolist()}]}]
    pred = [{"token": "t0", "vectors": [{"cls": "ped_crossing", "pts": UNIT.tolist(), "score": 0.9}]}]
    return write(tmp_path / "pred.json", pred), write(tmp_path / "gt.json", gt)


def test_cli_records_ring_sampling(
    tmp_path: Path, ring_files: tuple[Path, Path], capsys: pytest.CaptureFixture
) -> None:
    pred, gt = (str(p) for p in ring_files)
    default_out, distinct_out = tmp_path / "default.json", tmp_path / "distinct.json"
    assert main(["score", pred, gt, "--out", str(default_out)]) == 0
    assert "rings sampled 'maptr'" in capsys.readouterr().out
    assert main(["score", pred, gt, "--ring-sampling", "distinct", "--out", str(distinct_out)]) == 0
    assert "rings sampled 'distinct'" in capsys.readouterr().out
    default, distinct = json.loads(default_out.read_text()), json.loads(distinct_out.read_text())
    assert default["ring_sampling"] == "maptr" and distinct["ring_sampling"] == "distinct"
    assert default["mAP"] == distinct["mAP"] == pytest.approx(100 / 3)  # one class of three has GT
    assert score_files(*ring_files)["ring_sampling"] == "maptr"


def test_cli_rejects_unknown_ring_sampling(
    ring_files: tuple[Path, Path], capsys: pytest.CaptureFixture
) -> None:
    with pytest.raises(SystemExit) as info:
        main(["score", str(ring_files[0]), str(ring_files[1]), "--ring-sampling", "once"])
    assert info.value.code == 2
    assert "--ring-sampling: invalid choice: 'once'" in capsys.readouterr().err
    with pytest.raises(ScoreError, match="--ring-sampling: 'once' is not one of maptr, distinct") as err:
        score_files(*ring_files, ring_sampling="once")  # type: ignore[arg-type]
    assert "\n" not in str(err.value)
