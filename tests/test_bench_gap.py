"""The gap benchmark: its units are the generator's drives and intersections, its rows paired."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.bench_gap import INTERSECTION, centre_ahead, compare, match_runs
from shared.data.loader import V2IDataset
from shared.metrics.bootstrap import DRIVE, group_frames


def test_units_are_the_generator_s_drives_and_intersections(small_dataset: Path) -> None:
    ds = V2IDataset(small_dataset, split="val")
    tokens = [ds.refs[i].token for i in range(len(ds))]
    samples = [ds[i] for i in range(len(ds))]
    assert len(group_frames(tokens, DRIVE)) == len({s.sequence for s in samples}) > 0
    intersections = {s.sequence.split("_")[0] for s in samples}
    assert len(group_frames(tokens, INTERSECTION)) == len(intersections)
    assert len(group_frames(tokens, DRIVE)) < len(tokens)  # drives hold several frames


def test_drives_start_with_the_intersection_ahead(small_dataset: Path) -> None:
    ahead = centre_ahead(small_dataset)
    ds = V2IDataset(small_dataset, split="val")
    samples = [ds[i] for i in range(len(ds))]
    first = {s.sequence: min(t.frame for t in samples if t.sequence == s.sequence) for s in samples}
    firsts = [s for s in samples if s.frame == first[s.sequence]]
    assert firsts and len(ahead) == len(ds)
    # a drive starts 10-45 m before its stop line, which lies before the intersection's centre
    assert all(10.0 < ahead[s.token] < 80.0 for s in firsts)


def write(path: Path, offsets: list[float] | None) -> Path:
    """Four intersections, two drives of two frames each, one divider at y = 0; predictions
    ``offsets[k]`` metres off in intersection k (None: the GT file)."""
    frames = []
    for k in range(4):
        for d in range(2):
            for f in range(2):
                y = 0.0 if offsets is None else offsets[k]
                vec = {"cls": "divider", "pts": [[0.0, y], [10.0, y]]}
                if offsets is not None:
                    vec["score"] = 0.9
                frames.append({"token": f"int{k:03d}_d{d:03d}_f{f:03d}", "vectors": [vec]})
    path.write_text(json.dumps({"frames": frames}))
    return path


def test_compare_scores_vi_against_both_baselines(tmp_path: Path) -> None:
    gt = write(tmp_path / "gt.json", None)
    preds = {
        "vi": write(tmp_path / "vi.json", [0.1, 0.1, 0.1, 0.1]),
        "link_down": write(tmp_path / "down.json", [0.1, 0.7, 0.1, 0.7]),
        "vehicle_only": write(tmp_path / "v.json", [0.7, 0.7, 0.7, 3.0]),
    }
    rows = compare(match_runs(preds, gt), resamples=200)
    assert set(rows) == {"link_down", "vehicle_only"}
    for row in rows.values():
        assert row["drive"]["groups"] == 8 and row["intersection"]["groups"] == 4
        assert row["difference"] == pytest.approx(row["vi_mAP"] - row["baseline_mAP"], abs=0.011)
        assert row["difference"] > 0 and row["intersection"]["difference_ci95"][0] >= 0
    assert rows["vehicle_only"]["difference"] > rows["link_down"]["difference"]
    assert rows["vehicle_only"]["vi_mAP"] == pytest.approx(100 / 3, abs=0.01)  # dividers only: 100 AP
