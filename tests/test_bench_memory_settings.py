"""The memory-settings benchmark replays one predictions file through each setting asked."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.bench_memory_settings import settings_table
from shared.data.loader import V2IDataset
from shared.io import write_json_atomic
from shared.metrics.chamfer_ap import FrameVectors
from shared.training.evaluate import frames_json
from tests.test_map_memory import BEV


def test_rows_cover_the_grid_best_first(small_dataset: Path, tmp_path: Path) -> None:
    ds = V2IDataset(small_dataset, split="val")
    samples = [ds[i] for i in range(len(ds))]
    # the GT itself, each frame of a drive missing another element, which an earlier frame saw
    kept = [[e for k, e in enumerate(s.gt) if k != s.frame % len(s.gt)] for s in samples]
    frames = [FrameVectors(s.token, k, np.full(len(k), 0.9)) for s, k in zip(samples, kept, strict=True)]
    path = tmp_path / "predictions.json"
    write_json_atomic(path, frames_json(frames))
    grid = {"decay": [0.5, 0.8], "confirm": [0.0], "fuse": [0.0, 0.5]}
    rows = settings_table(small_dataset, [path, path], grid, BEV)
    assert len(rows) == 1 + 4 and [r["sum"] for r in rows] == sorted((r["sum"] for r in rows), reverse=True)
    single = next(r for r in rows if r["settings"] == "single")
    assert single["mAP"][0] == single["mAP"][1] < 100.0
    assert max(r["mAP"][0] for r in rows if r["settings"] != "single") > single["mAP"][0]
    with pytest.raises(SystemExit, match="no prediction"):
        write_json_atomic(path, frames_json(frames[1:]))
        settings_table(small_dataset, [path], grid, BEV)
