"""RSU feature averaging: the mean of a drive's last K messages, in capture order only, and the
same averaging in `v2i evaluate` as in the RSU process."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from shared.rsu_average import RsuAverage
from shared.training.evaluate import averaged_link, check_capture_order, run_evaluation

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


def test_the_evaluation_link_averages_per_drive_skips_items_without_an_rsu_and_then_encodes() -> None:
    average = RsuAverage(8)
    sent = []

    def codec(message: torch.Tensor) -> torch.Tensor:  # stands in for the wire codec, after the mean
        sent.append(message.clone())
        return message * 10

    def values(*v: float) -> torch.Tensor:
        return torch.tensor(v)[:, None, None, None].expand(-1, 2, 3, 3)

    first = [("d0", 0), ("d0", 1), ("d0", 2), ("d1", 0)]  # a batch over two drives
    link = averaged_link(average, first, torch.tensor([True, False, True, True]), codec)
    out = link(values(1.0, 2.0, 30.0))  # (d0, 1) had no RSU: the link never sees it
    assert out[:, 0, 0, 0].tolist() == [10.0, 15.0, 300.0]  # d0: 1, mean(1, 2); d1 afresh: 30
    later = averaged_link(average, [("d1", 1), ("d1", 2)], torch.tensor([True, True]), None)
    assert later(values(50.0, 70.0))[:, 0, 0, 0].tolist() == [40.0, 50.0]
    assert sent[0][:, 0, 0, 0].tolist() == [1.0, 1.5, 30.0]


def test_evaluation_refuses_drives_split_or_out_of_capture_order(tmp_path: Path) -> None:
    check_capture_order(tmp_path, [("a", 0), ("a", 1), ("b", 0), ("b", 3)])
    with pytest.raises(ValueError, match="drive a is split"):
        check_capture_order(tmp_path, [("a", 0), ("b", 0), ("a", 1)])
    with pytest.raises(ValueError, match="drive a frame 1 after 2"):
        check_capture_order(tmp_path, [("a", 2), ("a", 1)])
