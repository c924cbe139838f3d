"""`v2i average`: the weight average of checkpoints of one network."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from shared.checkpoint import CheckpointError, read_checkpoint
from shared.cli import main
from shared.training.average import average_checkpoints
from shared.training.train import train
from tests.test_training import tiny_cfg


def test_average_is_the_mean_of_the_weights_and_loads(small_dataset: Path, tmp_path: Path) -> None:
    a = train(tiny_cfg(), small_dataset, tmp_path / "a", max_steps=2, progress=False)
    b = train(tiny_cfg(), small_dataset, tmp_path / "b", max_steps=3, progress=False)
    out = average_checkpoints([a, b], tmp_path / "soup.pt", "v2i average test")
    wa, wb, mean = (read_checkpoint(p).weights for p in (a, b, out))
    floats = [k for k, v in wa.items() if v.is_floating_point()]
    assert any(not torch.equal(wa[k], wb[k]) for k in floats)  # the two runs differ
    for key in floats:
        torch.testing.assert_close(mean[key], (wa[key] + wb[key]) / 2, msg=key)
    soup = read_checkpoint(out)
    assert [s["checkpoint"] for s in soup.meta["averaged_from"]] == [str(a), str(b)]
    assert [s["steps"] for s in soup.meta["averaged_from"]] == [2, 3]
    first = read_checkpoint(a)  # the first file's network and training record describe the average
    assert soup.network == first.network and soup.training == first.training


def test_average_refuses_another_network_by_name(small_dataset: Path, tmp_path: Path) -> None:
    a = train(tiny_cfg(), small_dataset, tmp_path / "a", max_steps=1, progress=False)
    wider = tiny_cfg({"backbone": {"channels": 8}})
    b = train(wider, small_dataset, tmp_path / "b", max_steps=1, progress=False)
    with pytest.raises(CheckpointError, match=r"b/model.pt: another network .* differs in backbone"):
        average_checkpoints([a, b], tmp_path / "soup.pt", "test")
    assert not (tmp_path / "soup.pt").exists()
    with pytest.raises(CheckpointError, match="at least two"):
        average_checkpoints([a], tmp_path / "soup.pt", "test")


def test_cli_average_reports_bad_files_in_one_line(
    small_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = train(tiny_cfg(), small_dataset, tmp_path / "a", max_steps=1, progress=False)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"no")
    assert main(["average", str(a), str(junk), "--out", str(tmp_path / "soup.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "junk.pt" in err and "\n" not in err
    before = a.read_bytes()
    assert main(["average", str(a), str(a), "--out", str(a)]) == 2  # would overwrite a source
    assert a.read_bytes() == before
    assert main(["average", str(a), str(a), "--out", str(tmp_path / "same.pt")]) == 0
