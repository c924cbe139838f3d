"""RSU feature averaging: the mean of a drive's last K messages, in capture order only, and the
same averaging in `v2i evaluate` as in the RSU process."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from shared.rsu_average import RsuAverage
from shared.training.evaluate import run_evaluation

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "tiny-vi.pt"


def test_the_mean_of_the_last_k_messages_of_the_drive() -> None:
    average = RsuAverage(2)
    a, b, c = (torch.full((3, 2, 2), v) for v in (1.0, 3.0, 8.0))
    assert torch.equal(average("d0", 0, a), a)  # the drive's first frame: its own message
    assert torch.equal(average("d0", 1, b), torch.full((3, 2, 2), 2.0))
    assert torch.equal(average("d0", 2, c), torch.full((3, 2, 2), 5.5))  # a dropped out of the window
    assert torch.equal(average("d1", 0, a), a)  # another drive starts afresh
    assert torch.equal(RsuAverage(1)("d0", 5, c), c)  # K = 1: each frame's own message


def test_frames_out_of_order_or_k_below_one_are_refused() -> None:
    average = RsuAverage(3)
    average("d0", 4, torch.zeros(1))
    with pytest.raises(ValueError, match="drive d0 frame 4 came after frame 4"):
        average("d0", 4, torch.zeros(1))
    with pytest.raises(ValueError, match="frames must be >= 1, got 0"):
        RsuAverage(0)


def test_evaluate_averages_the_rsu_messages_of_each_drive(small_dataset: Path, tmp_path: Path) -> None:
    ckpt = SHIPPED  # a network that reads the RSU (a two-step one barely does, below rounding)
    runs = {}
    for k in (1, 3):
        out = tmp_path / f"k{k}"
        metrics = run_evaluation(ckpt, small_dataset, "vi", out, pictures=0, progress=False, rsu_average=k)
        assert metrics["rsu_average"] == k
        runs[k] = [
            [v["pts"] for v in f["vectors"]]
            for f in json.loads((out / "predictions.json").read_text())["frames"]
        ]
    plain = tmp_path / "plain"
    run_evaluation(ckpt, small_dataset, "vi", plain, pictures=0, progress=False)
    default = [
        [v["pts"] for v in f["vectors"]]
        for f in json.loads((plain / "predictions.json").read_text())["frames"]
    ]
    assert runs[1] == default  # K = 1 is the single-frame message, exactly
    assert runs[3][0] == runs[1][0]  # a drive's first frame has no earlier message to average
    assert runs[3] != runs[1]  # later frames read the averaged message
    with pytest.raises(ValueError, match="rsu_average must be >= 1"):
        run_evaluation(ckpt, small_dataset, "vi", tmp_path / "bad", pictures=0, progress=False, rsu_average=0)
