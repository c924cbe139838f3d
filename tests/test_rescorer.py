"""Learned pair scores: the features, the greedy labels, the fit, and `v2i rescore` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from shared.cli import main
from shared.geometry import BevGrid
from shared.map_elements import CLASSES, MapClass, MapElement
from shared.model.config import RescorerConfig
from shared.model.rescorer import (
    NUM_FEATURES,
    duplicate_cues,
    num_features,
    pair_features,
    pair_parts,
    shifted_support,
)
from shared.training.average import average_checkpoints
from shared.training.checkpoint import load_model, read
from shared.training.evaluate import run_evaluation
from shared.training.rescore import PairRows, fit, greedy_labels, rescore_checkpoint
from shared.training.train import train
from tests.test_training import tiny_cfg

GRID = BevGrid(front=30, rear=30, left=15, right=15, resolution=0.5)  # 120 x 60 cells


def outputs_with(points: torch.Tensor, logits: torch.Tensor, seg: torch.Tensor) -> list[dict]:
    """Two decoder layers' outputs, the first with its points 0.5 m behind the last's."""
    prev = {"pred_logits": logits - 1.0, "pred_points": points - torch.tensor([0.5 / 60, 0.0])}
    return [prev, {"pred_logits": logits, "pred_points": points, "bev_seg": seg}]


def test_features_have_their_documented_shape_and_the_duplicate_cues() -> None:
    b, n, k, nv = 2, 5, len(CLASSES), 6
    torch.manual_seed(0)
    points = torch.rand(b, n, nv, 2)
    points[:, 1] = points[:, 0]  # instance 1 is a copy of instance 0
    logits = torch.randn(b, n, k)
    logits[:, 0], logits[:, 1] = 3.0, 1.0  # the copy scores lower in every class
    seg = torch.randn(b, k, 120, 60)
    feats, base = pair_features(outputs_with(points, logits, seg), GRID, torch.tensor([True, False]), 0.5)
    assert feats.shape == (b, n, k, NUM_FEATURES) and base.shape == (b, n, k)
    assert torch.isfinite(feats).all()
    cues = duplicate_cues(base[..., 0], torch.zeros(b, n, n) + 5.0 * (1 - torch.eye(n)))
    assert (cues[..., 1] == 0).all()  # 5 m apart: no duplicates
    chamfer = torch.full((b, n, n), 5.0)
    chamfer[:, 0, 1] = chamfer[:, 1, 0] = 0.0
    cues = duplicate_cues(base[..., 0], chamfer)
    assert cues[0, 1, 1] == 1 and cues[0, 1, 0] == pytest.approx(float(base[0, 0, 0]))  # the copy
    assert cues[0, 0, 1] == 0 and cues[0, 0, 3] == 0  # the original: no better duplicate, ranked first
    assert feats[0, 0, 0, -4] == 1 and feats[1, 0, 0, -4] == 0  # the RSU flag, per item


def test_network_features_are_the_instance_feature_and_the_bev_along_the_element() -> None:
    b, n, k, nv, c = 1, 2, len(CLASSES), 6, 4
    x = torch.linspace(0.2, 0.8, nv)
    on_line = 1 - 31.5 / 60  # normalized y of column 31's centre (column 0 at the left)
    points = torch.stack(
        [torch.stack([x, torch.full_like(x, on_line)], -1), torch.stack([x, torch.full_like(x, 0.2)], -1)]
    )[None]  # (1, 2, Nv, 2): instance 0 on the column, instance 1 far from it
    outputs = outputs_with(points, torch.zeros(b, n, k), torch.zeros(b, k, 120, 60))
    bev = torch.zeros(b, c, 120, 60)
    bev[0, 2, :, 31] = 1.0  # channel 2 marks column 31
    outputs[-1]["instance_features"] = torch.arange(n * c, dtype=torch.float32).view(b, n, c)
    outputs[-1]["bev"] = bev
    feats, _ = pair_features(outputs, GRID, torch.tensor([True]), 0.5, network_features=True)
    assert feats.shape == (b, n, k, num_features(c, True)) == (b, n, k, NUM_FEATURES + 3 * c)
    network = feats[0, :, 0, 12 : 12 + 3 * c]  # after the 12 cues every class shares
    torch.testing.assert_close(network[:, :c], outputs[-1]["instance_features"][0])
    mean, peak = network[:, c : 2 * c], network[:, 2 * c :]
    assert mean[0, 2] == pytest.approx(1.0, abs=1e-4) and peak[0, 2] == pytest.approx(1.0, abs=1e-4)
    assert peak[1].abs().max() == 0 and mean[0, [0, 1, 3]].abs().max() == 0  # nothing elsewhere
    torch.testing.assert_close(feats[:, :, 1, 12 : 12 + 3 * c], feats[:, :, 0, 12 : 12 + 3 * c])


def test_shifted_support_finds_the_line_beside_an_element() -> None:
    seg = torch.full((1, 3, 120, 60), -8.0)
    seg[0, 1, :, 31] = 8.0  # a divider along column 31 (column 0 at the left)
    x = torch.linspace(0.2, 0.8, 6)
    on_line = 1 - 31.5 / 60  # normalized y of the column's centre
    points = torch.stack([x, torch.full_like(x, on_line - 1.0 / 30)], -1)[None, None]  # 1 m right of it
    shifted = shifted_support(seg, points, GRID)[0, 0, 1]  # (4,): forward, back, left, right
    assert shifted[2] > 0.9 and shifted[3] < 0.1 and shifted[0] < 0.1


def test_greedy_labels_follow_the_evaluation_matching() -> None:
    line = np.stack([np.linspace(0, 10, 5), np.zeros(5)], -1)
    gt = [MapElement(MapClass.DIVIDER, line)]
    points = np.stack([line, line, line + [0, 0.3], line + [0, 5.0]])  # (4 instances, 5, 2)
    base = np.zeros((4, len(CLASSES)))
    k = CLASSES.index(MapClass.DIVIDER)
    base[:, k] = [0.9, 0.8, 0.7, 0.6]
    labels = greedy_labels(points, base, gt)  # (4, K, 3): thresholds 0.2, 0.5, 1.0
    assert labels[0, k].all()  # on the GT, first in line
    assert not labels[1, k].any()  # its duplicate: the GT is taken
    assert not labels[3, k].any()  # 5 m away
    assert not labels[:, [c for c in range(len(CLASSES)) if c != k]].any()  # no GT of the other classes
    base[:, k] = [0.5, 0.4, 0.95, 0.6]  # the 0.3 m copy now comes first: a TP from 0.5 m on
    labels = greedy_labels(points, base, gt)
    assert labels[2, k].tolist() == [False, True, True] and labels[0, k].tolist() == [True, False, False]


def test_fit_learns_which_pairs_are_true() -> None:
    torch.manual_seed(1)
    features = torch.randn(20000, NUM_FEATURES)
    truth = (features[:, 3] + 0.5 * features[:, 7] > 1.0).float()
    labels = truth[:, None].expand(-1, 3).contiguous()
    features[:, 20] = 0.0  # constant in the fit, as a vehicle-only network's RSU flag
    rescorer, loss = fit(PairRows.dense(features), labels, hidden=16, steps=300)
    assert rescorer.std[20] == 1.0  # keeps its scale: a 1 in service is one unit, not a thousand
    prior = float(torch.nn.functional.binary_cross_entropy(labels.mean().expand_as(labels), labels))
    assert loss < 0.5 * prior
    scores = rescorer.scores(features).detach()
    assert scores[truth == 1].mean() > 0.7 > 0.1 > scores[truth == 0].mean()


def test_pair_rows_hold_each_instance_once_and_give_the_dense_rows() -> None:
    torch.manual_seed(2)
    points = torch.rand(2, 5, 10, 2)
    outputs = outputs_with(points, torch.randn(2, 5, 3), torch.randn(2, 3, 120, 60))
    outputs[-1]["instance_features"] = torch.randn(2, 5, 8)
    outputs[-1]["bev"] = torch.randn(2, 8, 120, 60)
    present = torch.tensor([True, False])
    dense, _ = pair_features(outputs, GRID, present, 0.5, network_features=True)  # (B, N, K, F)
    shared, own, _ = pair_parts(outputs, GRID, present, 0.5, network_features=True)
    rows = PairRows(shared.flatten(0, 1), own.flatten(0, 2), 3)
    flat = dense.flatten(0, 2)
    assert len(rows) == len(flat) == 30 and rows.instance.shape[0] == 10 and rows.width == flat.shape[1]
    picked = torch.tensor([0, 1, 2, 7, 29, 14])
    assert torch.equal(rows[picked], flat[picked])
    mean, std = rows.moments()
    assert torch.allclose(mean, flat.mean(0), atol=1e-5) and torch.allclose(std, flat.std(0), atol=1e-4)


def prediction_scores(out_dir: Path) -> list[list[float]]:
    frames = json.loads((out_dir / "predictions.json").read_text())["frames"]
    return [[v["score"] for v in f["vectors"]] for f in frames]


def test_rescore_writes_a_checkpoint_that_scores_with_it(small_dataset: Path, tmp_path: Path) -> None:
    ckpt = train(tiny_cfg(), small_dataset, tmp_path / "run", max_steps=2, progress=False)
    out = tmp_path / "rescored.pt"
    fitted = rescore_checkpoint(
        ckpt, [small_dataset], out, "test", hidden=8, steps=20, stride=1, progress=False
    )
    assert fitted["modes"] == ["vi", "v"] and fitted["pairs"] > 0  # a vi-dropout network: both inputs
    model, meta = load_model(out)
    assert model.rescorer is not None and model.cfg.rescorer.hidden == 8 and meta["rescorer"]["steps"] == 20
    assert model.cfg.rescorer.network_features and meta["rescorer"]["network_features"]
    assert model.rescorer.mean.shape == (num_features(model.cfg.backbone.channels, True),)
    original, _ = load_model(ckpt)
    for key, value in original.state_dict().items():  # the network itself is unchanged
        torch.testing.assert_close(model.state_dict()[key], value, msg=key)
    metrics = run_evaluation(out, small_dataset, "vi", tmp_path / "eval", pictures=0, progress=False)
    assert metrics["scores"] == "rescorer" and metrics["seg_rescore"] is None
    plain = run_evaluation(
        out, small_dataset, "vi", tmp_path / "plain", pictures=0, progress=False, seg_rescore=0.5
    )
    run_evaluation(ckpt, small_dataset, "vi", tmp_path / "before", pictures=0, progress=False)
    assert plain["scores"] == "line evidence ** 0.5"
    scores = {d: prediction_scores(tmp_path / d) for d in ("eval", "plain", "before")}
    assert scores["plain"] == scores["before"]  # --seg-rescore: the network's own scores, exactly
    assert scores["eval"] != scores["before"]  # by default the rescorer's
    # a fine-tune or an average starts from the network, not from its fitted rescorer
    again = train(tiny_cfg(), small_dataset, tmp_path / "again", max_steps=1, init=out, progress=False)
    assert load_model(again)[0].rescorer is None
    last = tmp_path / "run" / "last.pt"  # resumable state: never overwritten by the shipped form
    with pytest.raises(ValueError, match="training checkpoint"):
        rescore_checkpoint(last, [small_dataset], last, "test", hidden=8, steps=1, progress=False)
    cues = tmp_path / "cues.pt"  # the stage-15 form: the 28 cues alone, and it still scores
    rescore_checkpoint(
        ckpt, [small_dataset], cues, "test", hidden=8, steps=1, network_features=False, progress=False
    )
    payload = read(cues)  # as stage 15 wrote it: a config without the network_features key
    del payload["config"]["rescorer"]["network_features"]
    torch.save(payload, cues)
    assert load_model(cues)[0].rescorer.mean.shape == (NUM_FEATURES,)
    run_evaluation(cues, small_dataset, "vi", tmp_path / "cues", pictures=0, progress=False)
    soup = average_checkpoints([out, ckpt], tmp_path / "soup.pt", "test")
    assert load_model(soup)[0].rescorer is None and not any(
        k.startswith("rescorer.") for k in read(soup)["model"]
    )


def test_training_refuses_a_rescorer_in_its_config(small_dataset: Path, tmp_path: Path) -> None:
    cfg = tiny_cfg().model_copy(update={"rescorer": RescorerConfig(hidden=8)})
    with pytest.raises(ValueError, match="fitted after training"):
        train(cfg, small_dataset, tmp_path / "run", max_steps=1, progress=False)


def test_cli_rescore_reports_bad_input_in_one_line(
    small_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "missing.pt"
    assert (
        main(
            [
                "rescore",
                "--checkpoint",
                str(missing),
                "--data",
                str(small_dataset),
                "--out",
                str(tmp_path / "o.pt"),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "missing.pt" in err and "\n" not in err
    ckpt = train(tiny_cfg(), small_dataset, tmp_path / "run", max_steps=1, progress=False)
    args = [
        "rescore",
        "--checkpoint",
        str(ckpt),
        "--data",
        str(small_dataset),
        "--out",
        str(tmp_path / "o.pt"),
    ]
    assert main([*args, "--steps", "0"]) == 2
    assert "steps" in capsys.readouterr().err
    assert main([*args[:4], str(tmp_path / "nowhere"), *args[5:]]) == 2
    assert "nowhere" in capsys.readouterr().err and not (tmp_path / "o.pt").exists()
    not_a_dataset = tmp_path / "empty"
    not_a_dataset.mkdir()  # a second folder that is no dataset: refused before any forward pass
    assert main([*args[:5], str(not_a_dataset), *args[5:]]) == 2
    assert "empty" in capsys.readouterr().err and not (tmp_path / "o.pt").exists()
    assert main([*args, "--device", "bogus"]) == 2
    assert capsys.readouterr().err.strip() == "error: --device 'bogus': expected cpu, cuda or cuda:N"
    misfit = tmp_path / "misfit.pt"  # weights that do not fit the file's own config
    payload = read(ckpt)
    payload["config"]["decoder"]["layers"] += 1
    torch.save(payload, misfit)
    assert main([*args[:2], str(misfit), *args[3:]]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {misfit}: weights do not fit") and "\n" not in err
