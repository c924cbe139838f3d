"""Chamfer-distance AP (MapTR protocol) and the ``v2i score`` file-level API."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import numpy as np
import pytest

from shared.checkpoint import save_atomic
from shared.io import write_json_atomic
from shared.map_elements import MapClass, MapElement, resample
from shared.metrics.chamfer_ap import (
    FrameVectors,
    average_precision,
    chamfer_scores,
    evaluate,
    match_frame,
    resample_elements,
)
from shared.metrics.score import (
    ScoreError,
    format_table,
    load_frames,
    main,
    score_files,
    vector_json,
    write_metrics,
)
from shared.training.evaluate import frames_json

DIV, PED, STOP = MapClass.DIVIDER, MapClass.PED_CROSSING, MapClass.STOP_LINE
SQUARE = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]])


def hline(y: float, x0: float = 0.0, x1: float = 10.0) -> np.ndarray:
    return np.array([[x0, y], [(x0 + x1) / 2, y], [x1, y]])


def gt_frame(token: str, elements: list[MapElement]) -> FrameVectors:
    return FrameVectors(token, elements)


def pred_frame(token: str, elements: list[MapElement], scores: list[float]) -> FrameVectors:
    return FrameVectors(token, elements, np.array(scores))


def full_map() -> list[MapElement]:
    return [
        MapElement(PED, SQUARE + [20.0, 0.0]),
        MapElement(DIV, hline(0.0)),
        MapElement(STOP, hline(5.0, 0, 3)),
    ]


# --- chamfer --------------------------------------------------------------------------------------------


def test_chamfer_parallel_offset_is_the_offset() -> None:
    a = resample(hline(0.0), 100, False)[None]
    b = resample(hline(0.3), 100, False)[None]
    assert chamfer_scores(a, b) == pytest.approx(np.array([[-0.3]]), abs=1e-9)
    assert chamfer_scores(a, a) == pytest.approx(np.array([[0.0]]), abs=1e-12)


def test_chamfer_shapes_and_vectorization() -> None:
    preds = resample_elements([MapElement(DIV, hline(y)) for y in (0.0, 1.0, 2.5)])
    gts = resample_elements([MapElement(DIV, hline(y)) for y in (0.5, 2.0)])
    scores = chamfer_scores(preds, gts)
    assert preds.shape == (3, 100, 2) and scores.shape == (3, 2)
    assert scores == pytest.approx(-np.abs(np.array([[0.0], [1.0], [2.5]]) - np.array([[0.5, 2.0]])))
    assert chamfer_scores(preds, gts[:0]).shape == (3, 0)


def test_chamfer_asymmetric_lengths_averages_both_directions() -> None:
    short = resample(hline(0.0, 0.0, 5.0), 100, False)[None]
    long = resample(hline(0.0, 0.0, 10.0), 100, False)[None]
    xs, xl = np.linspace(0, 5, 100), np.linspace(0, 10, 100)  # both on y = 0: 1-D nearest distances
    gap = np.abs(xs[:, None] - xl[None, :])
    expected = -(gap.min(axis=1).mean() + gap.min(axis=0).mean()) / 2
    assert expected < -0.6  # the long line's far half (mean gap 2.5 over half its points) dominates
    assert chamfer_scores(short, long)[0, 0] == pytest.approx(expected, abs=1e-9)
    assert chamfer_scores(long, short)[0, 0] == pytest.approx(expected, abs=1e-9)


def test_reversed_polyline_same_chamfer() -> None:
    pts = np.array([[0.0, 0.0], [3.0, 1.0], [7.0, -2.0], [9.0, 0.5]])
    gt = resample(pts + 0.2, 100, False)[None]
    forward = chamfer_scores(resample(pts, 100, False)[None], gt)
    backward = chamfer_scores(resample(pts[::-1], 100, False)[None], gt)
    assert forward == pytest.approx(backward, abs=1e-9)
    assert chamfer_scores(
        resample(pts, 100, False)[None], resample(pts[::-1], 100, False)[None]
    ) == pytest.approx(np.zeros((1, 1)), abs=1e-9)


def test_closed_polygon_with_or_without_closing_vertex() -> None:
    open_ring = MapElement(PED, SQUARE)
    closed_ring = MapElement(PED, np.concatenate([SQUARE, SQUARE[:1]]))
    assert resample_elements([open_ring]) == pytest.approx(resample_elements([closed_ring]))
    # the closing edge (0,3)->(0,0) is part of the ring: some points lie on x = 0
    assert np.sum(np.isclose(resample_elements([open_ring])[0, :, 0], 0.0)) > 10
    pred = pred_frame("f", [MapElement(PED, SQUARE + [0.1, 0.0])], [0.9])
    a = evaluate([pred], [gt_frame("f", [open_ring])])
    b = evaluate([pred], [gt_frame("f", [closed_ring])])
    assert a == b
    assert a["classes"]["ped_crossing"]["AP"] == pytest.approx(100.0)


# --- matching -------------------------------------------------------------------------------------------


def test_duplicate_detection_is_false_positive() -> None:
    pair = np.array([[-0.05], [-0.01]])
    tp = match_frame(pair, np.array([0.5, 0.9]), 0.5)
    assert tp.tolist() == [False, True]  # higher confidence visits first and takes the GT


def test_no_fallback_to_second_best_gt() -> None:
    gts = resample_elements([MapElement(DIV, hline(0.0)), MapElement(DIV, hline(0.4))])
    preds = resample_elements([MapElement(DIV, hline(0.0)), MapElement(DIV, hline(0.1))])
    pair = chamfer_scores(preds, gts)
    assert pair[1, 1] >= -0.5 and pair[1, 0] > pair[1, 1]  # second pred would match GT 1, but GT 0 is best
    assert match_frame(pair, np.array([0.9, 0.8]), 0.5).tolist() == [True, False]
    frames_gt = [gt_frame("f", [MapElement(DIV, hline(0.0)), MapElement(DIV, hline(0.4))])]
    frames_pred = [pred_frame("f", [MapElement(DIV, hline(0.0)), MapElement(DIV, hline(0.1))], [0.9, 0.8])]
    out = evaluate(frames_pred, frames_gt, thresholds=[0.5])
    assert out["classes"]["divider"]["AP"] == pytest.approx(50.0)  # TP, FP with 2 GT; fallback would be 100


def test_threshold_boundary_and_empty_inputs() -> None:
    assert match_frame(np.array([[-0.5]]), np.array([1.0]), 0.5).tolist() == [True]
    assert match_frame(np.array([[-0.5001]]), np.array([1.0]), 0.5).tolist() == [False]
    assert match_frame(np.zeros((2, 0)), np.array([1.0, 0.5]), 0.5).tolist() == [False, False]
    assert match_frame(np.zeros((0, 3)), np.zeros(0), 0.5).tolist() == []


# --- AP -------------------------------------------------------------------------------------------------


def test_average_precision_by_hand() -> None:
    # ranked TP, FP, TP with 3 GT: recall 1/3, 1/3, 2/3; precision 1, 1/2, 2/3
    # envelope: 1 on (0, 1/3], 2/3 on (1/3, 2/3], 0 beyond -> AP = 1/3 + 2/9 = 5/9
    tp = np.array([True, False, True])
    assert average_precision(tp, np.array([0.9, 0.8, 0.7]), 3) == pytest.approx(5 / 9)
    # ranking comes from the scores, not the input order
    assert average_precision(tp[::-1], np.array([0.7, 0.8, 0.9]), 3) == pytest.approx(5 / 9)
    # FP, TP, TP with 2 GT: precision 0, 1/2, 2/3 -> envelope 2/3 over recall (0, 1] -> 2/3
    assert average_precision(np.array([False, True, True]), np.array([3.0, 2.0, 1.0]), 2) == pytest.approx(
        2 / 3
    )
    assert average_precision(np.array([True]), np.array([1.0]), 0) == 0.0
    assert average_precision(np.zeros(0, bool), np.zeros(0), 4) == 0.0


def test_average_precision_stable_on_ties() -> None:
    # equal scores keep input order: TP then FP -> 1 * 1/2 recall; FP then TP -> 1/2 * 1/2
    assert average_precision(np.array([True, False]), np.array([0.5, 0.5]), 2) == pytest.approx(0.5)
    assert average_precision(np.array([False, True]), np.array([0.5, 0.5]), 2) == pytest.approx(0.25)


# --- evaluate -------------------------------------------------------------------------------------------


def test_perfect_prediction_is_100() -> None:
    gt = [gt_frame("a", full_map()), gt_frame("b", full_map()[:2])]
    preds = [pred_frame("a", full_map(), [0.9, 0.8, 0.7]), pred_frame("b", full_map()[:2], [0.6, 0.5])]
    out = evaluate(preds, gt)
    assert out["mAP"] == pytest.approx(100.0)
    assert out["frames"] == 2 and out["thresholds"] == [0.2, 0.5, 1.0]
    assert out["classes"]["divider"]["num_gt"] == 2 and out["classes"]["stop_line"]["num_pred"] == 1
    assert out["classes_without_gt"] == []


def test_offset_03_fp_at_02_tp_at_05_and_10() -> None:
    gt = [gt_frame("a", full_map())]
    shifted = [MapElement(e.cls, e.points + [0.0, 0.3]) if e.cls is DIV else e for e in full_map()]
    out = evaluate([pred_frame("a", shifted, [0.9, 0.8, 0.7])], gt)
    div = out["classes"]["divider"]
    assert div["per_threshold"] == pytest.approx({"0.2": 0.0, "0.5": 100.0, "1.0": 100.0})
    assert div["AP"] == pytest.approx(200 / 3)
    assert out["mAP"] == pytest.approx((100 + 200 / 3 + 100) / 3)
    assert out["mAP_per_threshold"]["0.2"] == pytest.approx(200 / 3)


def test_scores_pooled_and_sorted_across_frames() -> None:
    gt = [gt_frame("a", [MapElement(DIV, hline(0.0))]), gt_frame("b", [MapElement(DIV, hline(0.0))])]
    preds = [
        pred_frame("a", [MapElement(DIV, hline(0.0))], [0.3]),  # TP, low confidence
        pred_frame("b", [MapElement(DIV, hline(20.0))], [0.9]),  # FP, high confidence
    ]
    # pooled ranking FP(0.9), TP(0.3): precision 0, 1/2 at recall 0, 1/2 -> AP 0.25 (frame order: 0.5)
    out = evaluate(preds, gt, thresholds=[0.5])
    assert out["classes"]["divider"]["AP"] == pytest.approx(25.0)


def test_unpredicted_gt_frame_counts_as_misses_and_no_gt_flag() -> None:
    gt = [gt_frame("a", [MapElement(DIV, hline(0.0))]), gt_frame("b", [MapElement(DIV, hline(3.0))])]
    out = evaluate([pred_frame("a", [MapElement(DIV, hline(0.0))], [0.9])], gt)
    assert out["classes"]["divider"]["AP"] == pytest.approx(50.0)
    assert out["classes"]["divider"]["num_gt"] == 2
    assert out["classes"]["ped_crossing"]["no_gt"] and out["classes"]["ped_crossing"]["AP"] == 0.0
    assert sorted(out["classes_without_gt"]) == ["ped_crossing", "stop_line"]
    assert out["mAP"] == pytest.approx(50.0 / 3)


def test_evaluate_rejects_bad_frames() -> None:
    gt = [gt_frame("a", [])]
    with pytest.raises(ValueError, match="not in the GT"):
        evaluate([pred_frame("z", [], [])], gt)
    with pytest.raises(ValueError, match="no scores"):
        evaluate([gt_frame("a", [])], gt)
    with pytest.raises(ValueError, match="duplicated"):
        evaluate([], gt + gt)
    with pytest.raises(ValueError, match="thresholds"):
        evaluate([], gt, thresholds=[0.0])


# --- files and CLI --------------------------------------------------------------------------------------


def vec(cls: str, pts: np.ndarray | list, score: float | None = None) -> dict:
    out: dict = {"cls": cls, "pts": np.asarray(pts, dtype=float).tolist()}
    if score is not None:
        out["score"] = score
    return out


def write(path: Path, frames: list[dict] | object) -> Path:
    path.write_text(json.dumps({"frames": frames}) if isinstance(frames, list) else str(frames))
    return path


@pytest.fixture
def files(tmp_path: Path) -> tuple[Path, Path]:
    gt = [
        {"token": "t0", "vectors": [vec("divider", hline(0.0)), vec("ped_crossing", SQUARE)]},
        {"token": "t1", "vectors": [vec("stop_line", hline(2.0, 0, 3))]},
    ]
    pred = [
        {
            "token": "t0",
            "vectors": [
                vec("divider", hline(0.3), 0.8),
                vec("ped_crossing", np.vstack([SQUARE, SQUARE[:1]]), 0.9),
            ],
        },
        {"token": "t1", "vectors": [vec("stop_line", hline(2.0, 0, 3), 0.7)]},
    ]
    return write(tmp_path / "pred.json", pred), write(tmp_path / "gt.json", gt)


def test_score_files_roundtrip(files: tuple[Path, Path]) -> None:
    out = score_files(*files)
    assert out["classes"]["divider"]["AP"] == pytest.approx(200 / 3)
    assert out["classes"]["ped_crossing"]["AP"] == pytest.approx(100.0)
    table = format_table(out)
    assert "divider" in table and "AP@0.2" in table and table.splitlines()[-2].startswith("mAP")
    frames = load_frames(files[0], "prediction")
    assert frames[0].scores is not None and frames[0].scores.tolist() == [0.8, 0.9]


def test_bad_files_give_one_line_error_naming_file(tmp_path: Path, files: tuple[Path, Path]) -> None:
    good_pred, good_gt = files
    one = [{"token": "t0", "vectors": []}]
    bad_preds = {
        "missing.json": (None, "file is missing"),
        "corrupt.json": ("{not json", "corrupt JSON"),
        "digits.json": ('{"frames": ' + "9" * 5000 + "}", "unreadable JSON (ValueError"),
        "deep.json": ("[" * 100_000 + "]" * 100_000, "unreadable JSON (RecursionError"),
        "root.json": ("[1, 2]", "<root>"),
        "nan.json": (
            '{"frames": [{"token": "t0", "vectors": [{"cls": "divider", "pts": [[0, NaN], [1, 1]], '
            '"score": 1}]}]}',
            "finite",
        ),
        "cls.json": ([{"token": "t0", "vectors": [vec("lane", hline(0), 1.0)]}], "stop_line"),
        "short.json": ([{"token": "t0", "vectors": [vec("divider", [[0, 0]], 1.0)]}], "at least 2 points"),
        "noscore.json": ([{"token": "t0", "vectors": [vec("divider", hline(0))]}], "missing 'score'"),
        "token.json": ([{"token": "zz", "vectors": []}], "prediction token 'zz'"),
        "dup.json": (one + one, "duplicated token 't0'"),
    }
    cases = []
    for name, (content, fragment) in bad_preds.items():
        path = tmp_path / name if content is None else write(tmp_path / name, content)
        cases.append((path, good_gt, path, fragment))
    dup_gt = write(tmp_path / "dupgt.json", one + one)
    cases.append((good_pred, dup_gt, dup_gt, "duplicated token"))
    for pred, gt, bad, fragment in cases:
        with pytest.raises(ScoreError) as info:
            score_files(pred, gt)
        msg = str(info.value)
        assert msg.startswith(str(bad)) and fragment in msg and "\n" not in msg, msg


def test_unknown_class_lists_allowed(tmp_path: Path, files: tuple[Path, Path]) -> None:
    pred = write(tmp_path / "p.json", [{"token": "t0", "vectors": [vec("lane", hline(0), 1.0)]}])
    with pytest.raises(ScoreError, match=r"frames\[0\]\.vectors\[0\]\.cls: unknown class 'lane' \(allowed: "):
        score_files(pred, files[1])


def test_cli_writes_metrics_json(
    tmp_path: Path, files: tuple[Path, Path], capsys: pytest.CaptureFixture
) -> None:
    out_path = tmp_path / "sub" / "metrics.json"
    rc = main(
        ["score", str(files[0]), str(files[1]), "--thresholds", "0.5,1.0", "1.5", "--out", str(out_path)]
    )
    assert rc == 0
    metrics = json.loads(out_path.read_text())
    assert {"mAP", "thresholds", "classes", "frames"} <= set(metrics)
    assert metrics["thresholds"] == [0.5, 1.0, 1.5] and metrics["frames"] == 2
    for name in ("ped_crossing", "divider", "stop_line"):
        assert {"AP", "per_threshold", "num_gt", "num_pred"} <= set(metrics["classes"][name])
        assert set(metrics["classes"][name]["per_threshold"]) == {"0.5", "1.0", "1.5"}
    assert metrics["mAP"] == pytest.approx(100.0)
    assert "mAP" in capsys.readouterr().out
    assert [p.name for p in out_path.parent.iterdir()] == ["metrics.json"]  # no temporary file left


def test_cli_error_exits_2(tmp_path: Path, files: tuple[Path, Path], capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as info:
        main(["score", str(tmp_path / "nope.json"), str(files[1])])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "nope.json" in err and err.count("\n") == 1


def test_write_metrics_atomic_replace(tmp_path: Path) -> None:
    path = tmp_path / "m.json"
    path.write_text("old")
    write_metrics({"mAP": 1.5}, path)
    assert json.loads(path.read_text()) == {"mAP": 1.5}
    with pytest.raises(ScoreError, match="cannot write"):
        write_metrics({"mAP": 1.5}, path / "x.json")  # parent is a file


def test_files_keep_what_decides_a_match(tmp_path: Path) -> None:
    """A prediction 0.2004 m off is a FP at 0.2 m; rounded to the millimetre it would be a TP."""
    gt = [gt_frame("t0", [MapElement(DIV, hline(0.0))])]
    pred = [pred_frame("t0", [MapElement(DIV, hline(0.2004))], [0.123456789])]
    paths = []
    for name, frames in (("pred.json", pred), ("gt.json", gt)):
        paths.append(tmp_path / name)
        paths[-1].write_text(json.dumps(frames_json(frames)))
    from_files = score_files(*paths, thresholds=[0.2, 0.5])
    in_memory = evaluate(pred, gt, [0.2, 0.5])
    assert from_files["classes"]["divider"]["per_threshold"] == {"0.2": 0.0, "0.5": 100.0}
    assert from_files["mAP"] == in_memory["mAP"]
    assert load_frames(paths[0], "prediction")[0].scores.tolist() == [0.123457]


def test_atomic_writes_leave_files_as_readable_as_a_plain_write(tmp_path: Path) -> None:
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    write_json_atomic(tmp_path / "m.json", {"a": 1})
    save_atomic({"a": 1}, tmp_path / "c.pt")
    mode = stat.S_IMODE(plain.stat().st_mode)
    assert stat.S_IMODE((tmp_path / "m.json").stat().st_mode) == mode
    assert stat.S_IMODE((tmp_path / "c.pt").stat().st_mode) == mode


def test_vector_json_writes_ground_plane_points() -> None:
    element = MapElement(MapClass.DIVIDER, np.array([[0.0, 0.0, 0.3], [1.0, 1.0, 0.3]]))
    assert vector_json(element) == {"cls": "divider", "pts": [[0.0, 0.0], [1.0, 1.0]]}


def test_a_frame_queued_behind_the_one_before_counts_as_behind_not_as_its_own_time() -> None:
    from shared.metrics.report import build_report, frame_times

    assert frame_times(1_000_000, 900_000, 1_150_000) == (150.0, 0.0)  # on time: camera to map
    assert frame_times(1_000_000, 1_400_000, 1_550_000) == (150.0, 400.0)  # waited 400 ms for the vehicle
    frames = [
        {"compute_ms": 100.0, "frame_ms": 150.0, "behind_ms": b, "e2e_ms": 150.0 + b, "used_rsu": False}
        for b in (0.0, 400.0)
    ]
    report = build_report(frames, {"received": 0, "used": 0, "stale": 0, "rejected": {}}, [], 1.0, {})
    assert report["fps"]["end_to_end"] == round(2 / 0.3, 2) and report["behind_ms"]["p99"] > 390
