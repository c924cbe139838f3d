"""Training, exact resume, checkpoints and evaluation, on a tiny model and the small dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from shared.checkpoint import FORMAT, VERSION, CheckpointError, load_network, read_checkpoint, read_payload
from shared.data.loader import V2IDataset
from shared.metrics.score import score_files
from shared.model.inputs import collate, upsampling_note
from shared.model.v2i_hd import build_network
from shared.pipeline.config import PipelineConfig
from shared.training.config import RunConfig, load_run_config
from shared.training.criterion import build_criterion, total_loss
from shared.training.data import MapDataset, forward_batch
from shared.training.evaluate import run_evaluation
from shared.training.train import sparse_link, train
from shared.wire import CodecSpec, decode_tensor, encode_tensor

# a network small enough to train a few steps in a test
TINY_NETWORK = {
    "image_size": (64, 96),
    "ego_bev": {"front": 30, "rear": 30, "left": 15, "right": 15, "resolution": 2.0},
    "rsu_bev": {"front": 40, "rear": 40, "left": 40, "right": 40, "resolution": 4.0},
    "backbone": {"channels": 16},
    "decoder": {"instances": 4, "points": 4, "layers": 2, "ffn": 32, "heads": 2},
}
TINY = {"network": TINY_NETWORK, "train": {"epochs": 2, "batch_size": 2, "warmup_steps": 2}}


def tiny_cfg(network: dict | None = None, **sections: dict) -> RunConfig:
    """The test run: TINY with ``network`` keys and whole other sections (loss, train) changed."""
    return load_run_config(
        "tiny", overrides={**TINY, "network": {**TINY_NETWORK, **(network or {})}, **sections}
    )


def weights(path: Path) -> dict[str, torch.Tensor]:
    return read_checkpoint(path).weights


def test_resume_continues_exactly(small_dataset: Path, tmp_path: Path) -> None:
    cfg = tiny_cfg()
    straight = train(cfg, small_dataset, tmp_path / "a", max_steps=4, save_every=1, progress=False)
    assert (
        train(cfg, small_dataset, tmp_path / "b", max_steps=4, stop_after=2, progress=False) is None
    )  # killed
    resumed = train(
        cfg, small_dataset, tmp_path / "b", max_steps=4, resume=True, save_every=1, progress=False
    )
    assert read_payload(tmp_path / "b" / "last.pt")["step"] == 4
    a, b = weights(straight), weights(resumed)
    for key in a:
        torch.testing.assert_close(a[key], b[key], msg=f"{key} differs after resume")
    # the run's schedule and history carry over, and a resume cannot quietly become another run
    assert read_checkpoint(resumed).meta["loss_history"] == read_checkpoint(straight).meta["loss_history"]
    train(cfg, small_dataset, tmp_path / "c", max_steps=4, stop_after=2, progress=False)
    other = tiny_cfg(train={**TINY["train"], "lr": 1.0})
    with pytest.raises(ValueError, match=r"^--resume: .*last.pt was trained with train.lr = 0.0005, not 1.0"):
        train(other, small_dataset, tmp_path / "c", resume=True, progress=False)
    with pytest.raises(ValueError, match=r"runs 4 steps in all, not --max-steps 3"):
        train(cfg, small_dataset, tmp_path / "c", max_steps=3, resume=True, progress=False)
    assert read_payload(tmp_path / "c" / "last.pt")["step"] == 2  # refused runs leave the run as it was
    assert train(cfg, small_dataset, tmp_path / "c", resume=True, progress=False) is not None
    assert read_payload(tmp_path / "c" / "last.pt")["step"] == 4  # the stored 4, without --max-steps


def test_evaluate_writes_scoreable_predictions(small_dataset: Path, tmp_path: Path) -> None:
    ckpt = train(tiny_cfg(), small_dataset, tmp_path / "run", max_steps=2, progress=False)
    stored = read_checkpoint(ckpt)
    assert stored.meta["steps"] == 2 and stored.network.decoder.instances == 4 and not stored.profiles
    metrics = run_evaluation(ckpt, small_dataset, "vi", tmp_path / "eval", pictures=1, progress=False)
    assert set(metrics["classes"]) == {"ped_crossing", "divider", "stop_line"} and metrics["frames"] == 3
    assert list(tmp_path.joinpath("eval").glob("*.png")), "comparison pictures are written"
    rescored = score_files(tmp_path / "eval" / "predictions.json", tmp_path / "eval" / "gt.json")
    assert rescored["mAP"] == pytest.approx(metrics["mAP"])
    assert json.loads((tmp_path / "eval" / "metrics.json").read_text())["mode"] == "vi"
    fast = run_evaluation(
        ckpt, small_dataset, "vi", tmp_path / "bf16", pictures=0, progress=False, precision="bf16"
    )
    assert fast["precision"] == "bf16" and metrics["precision"] == "fp32"
    # a network without fitted heads runs its own top pairs, scored by the BEV line evidence; a
    # profile given whole runs as it says
    assert metrics["pipeline"]["scores"] == "line_evidence" and metrics["profile"] == "default"
    plain = run_evaluation(
        ckpt,
        small_dataset,
        "vi",
        tmp_path / "plain",
        pictures=0,
        progress=False,
        profile=PipelineConfig(scores="class"),
    )
    assert plain["pipeline"]["scores"] == "class" and plain["profile"] == "given"
    scores = [
        [
            v["score"]
            for f in json.loads((tmp_path / d / "predictions.json").read_text())["frames"]
            for v in f["vectors"]
        ]
        for d in ("eval", "plain")
    ]
    assert max(scores[0]) < max(scores[1])  # a probability times evidence below 1
    with pytest.raises(CheckpointError, match="needs a fitted rescorer"):
        run_evaluation(
            ckpt, small_dataset, "vi", tmp_path / "bad", pictures=0, progress=False, profile=PipelineConfig()
        )
    with pytest.raises(CheckpointError, match="has no profile 'fast'"):
        run_evaluation(
            ckpt, small_dataset, "vi", tmp_path / "bad", pictures=0, progress=False, profile="fast"
        )


def test_bad_checkpoints_are_named(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="missing"):
        read_checkpoint(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        read_checkpoint(tmp_path / "junk.pt")
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a V2I-HD checkpoint"):
        read_checkpoint(tmp_path / "other.pt")
    torch.save({"format": FORMAT, "version": 1, "config": {}, "model": {}}, tmp_path / "old.pt")
    with pytest.raises(
        CheckpointError, match=r"old.pt: checkpoint format version 1, this code reads version 2"
    ):
        read_checkpoint(tmp_path / "old.pt")
    # a config this code cannot read (a newer writer's key): one line naming the file and the key
    newer = tmp_path / "newer.pt"
    network = {**tiny_cfg().network.model_dump(), "future_knob": 1}
    pipeline = {"heads": {}, "weights": {}, "profiles": {}}
    torch.save(
        {
            "format": FORMAT,
            "version": VERSION,
            "network": {"config": network, "weights": {}},
            "pipeline": pipeline,
        },
        newer,
    )
    with pytest.raises(CheckpointError, match=r"newer.pt: checkpoint config: future_knob: Extra") as caught:
        read_checkpoint(newer)
    assert "\n" not in str(caught.value)


def test_init_starts_from_another_runs_weights(small_dataset: Path, tmp_path: Path) -> None:
    first = train(tiny_cfg(), small_dataset, tmp_path / "a", max_steps=2, progress=False)
    # zero steps of the second stage: what it exports is exactly what it started from
    second = train(tiny_cfg(), small_dataset, tmp_path / "b", max_steps=0, init=first, progress=False)
    a, b = weights(first), weights(second)
    for key in a:
        torch.testing.assert_close(a[key], b[key], msg=f"{key} not loaded by --init")
    lineage = read_checkpoint(second).meta["init_from"]
    assert [stage["steps"] for stage in lineage] == [2] and lineage[0]["checkpoint"] == str(first)


def test_init_rejects_a_different_network(small_dataset: Path, tmp_path: Path) -> None:
    first = train(tiny_cfg(), small_dataset, tmp_path / "a", max_steps=1, progress=False)
    other = tiny_cfg({"decoder": {**TINY_NETWORK["decoder"], "instances": 6}})
    with pytest.raises(CheckpointError, match=r"different network.*decoder"):
        train(other, small_dataset, tmp_path / "b", max_steps=1, init=first, progress=False)
    # same config but a tensor this network has no place for: a one-line error, not torch's
    payload = read_payload(first)
    payload["network"]["weights"]["stray.weight"] = torch.zeros(1)
    stray = tmp_path / "stray.pt"
    torch.save(payload, stray)
    with pytest.raises(CheckpointError, match=r"does not fit.*stray.weight"):
        train(tiny_cfg(), small_dataset, tmp_path / "c", max_steps=1, init=stray, progress=False)


def test_init_may_add_a_bev_encoder_to_a_run_without_one(small_dataset: Path, tmp_path: Path) -> None:
    ipm = {"view_transform": {"kind": "ipm"}}
    plain = tiny_cfg({**ipm, "bev_encoder": {"blocks": 0}})
    first = train(plain, small_dataset, tmp_path / "a", max_steps=1, progress=False)
    grown = tiny_cfg({**ipm, "rsu_bev": {**TINY_NETWORK["rsu_bev"], "resolution": 2.0}})
    assert grown.network.bev_encoder.blocks > 0
    second = train(grown, small_dataset, tmp_path / "b", max_steps=0, init=first, progress=False)
    stage = read_checkpoint(second).meta["init_from"][-1]
    assert stage["added_modules"] == ["bev_encoder"] and stage["changed_from"]["rsu_bev"]["resolution"] == 4.0
    a, b = weights(first), weights(second)
    assert any(k.startswith("bev_encoder.") for k in b) and not any(k.startswith("bev_encoder.") for k in a)
    for key in a:
        torch.testing.assert_close(a[key], b[key], msg=f"{key} not loaded by --init")
    # the way back would drop trained weights: refused
    with pytest.raises(CheckpointError, match=r"different network.*bev_encoder"):
        train(plain, small_dataset, tmp_path / "c", max_steps=1, init=second, progress=False)
    # GKT learns one query per RSU cell: another RSU grid does not fit
    gkt = train(tiny_cfg(), small_dataset, tmp_path / "d", max_steps=1, progress=False)
    regrid = tiny_cfg({"rsu_bev": {**TINY_NETWORK["rsu_bev"], "resolution": 2.0}})
    with pytest.raises(CheckpointError, match=r"different network.*rsu_bev"):
        train(regrid, small_dataset, tmp_path / "e", max_steps=1, init=gkt, progress=False)
    # ... even when the cell count stays the same (the queries would land on other cells)
    same_cells = {"front": 20, "rear": 20, "left": 20, "right": 20, "resolution": 2.0}
    shifted = tiny_cfg({"rsu_bev": same_cells})
    with pytest.raises(CheckpointError, match=r"different network.*rsu_bev"):
        train(shifted, small_dataset, tmp_path / "f", max_steps=1, init=gkt, progress=False)


def test_init_may_give_the_rsu_cameras_another_input_size(small_dataset: Path, tmp_path: Path) -> None:
    first = train(tiny_cfg(), small_dataset, tmp_path / "a", max_steps=1, progress=False)
    larger = tiny_cfg({"rsu_image_size": (96, 144)})
    ds = V2IDataset(small_dataset, "train")
    i = next(i for i in range(len(ds)) if ds[i].roadside)
    same, item = (MapDataset(ds, cfg.network, mode="vi", augment=False)[i] for cfg in (tiny_cfg(), larger))
    assert item.rsu_images.shape[-2:] == (96, 144) and item.front.shape[-2:] == (64, 96)
    # the intrinsics follow the RSU images (1.5x the pixels), the front camera's stay
    cams = item.rsu_mask  # padding cameras keep identity intrinsics
    torch.testing.assert_close(item.rsu_intrinsics[cams, :2], 1.5 * same.rsu_intrinsics[cams, :2])
    torch.testing.assert_close(item.front_intrinsics, same.front_intrinsics)
    second = train(larger, small_dataset, tmp_path / "b", max_steps=1, init=first, progress=False)
    stage = read_checkpoint(second).meta["init_from"][-1]
    assert stage["changed_from"] == {"rsu_image_size": None}
    assert load_network(read_checkpoint(second)).rsu_view.image_size == (96, 144)


def test_evaluation_names_cameras_it_must_upsample(small_dataset: Path) -> None:
    sample = next(s for s in V2IDataset(small_dataset, "val") if s.roadside)  # images 96 x 64
    assert upsampling_note(sample, tiny_cfg().network) is None
    larger = tiny_cfg({"rsu_image_size": (96, 144)}).network
    note = upsampling_note(sample, larger)
    assert note is not None and "rsu_cam0 96x64 -> 144x96" in note and "front" not in note
    assert upsampling_note(sample, larger, rsu=False) is None  # vehicle-only runs read no RSU image


def test_sparse_link_delivers_what_the_sparse_codec_delivers() -> None:
    torch.manual_seed(0)
    message = torch.randn(3, 5, 8, 8)
    message[:, -1] *= 4  # confidence logits well away from the threshold
    got = sparse_link(prob=1.0, threshold=0.5)(message)
    spec = CodecSpec(quant="fp32", sparse_threshold=0.5, compression="none")
    for item, arrived in zip(message.numpy(), got.numpy(), strict=True):
        data, header = encode_tensor(item, spec)
        np.testing.assert_array_equal(arrived, decode_tensor(data, header, item.shape))
    assert torch.equal(sparse_link(prob=0.0, threshold=0.5)(message), message)


def test_relevance_loss_teaches_the_rsu_confidence(small_dataset: Path) -> None:
    cfg = tiny_cfg()
    view = MapDataset(V2IDataset(small_dataset, split="train"), cfg.network, "vi", augment=False)
    items = [view[0], view[1]]
    assert items[0].target["rsu_relevance"].shape == cfg.network.rsu_bev.to_grid().shape
    assert 0 < float(items[0].target["rsu_relevance"].mean()) < 1
    model = build_network(cfg.network)
    losses = total_loss(
        cfg.loss, build_criterion(cfg.loss), forward_batch(model, collate(items)), [i.target for i in items]
    )
    assert losses["loss_rsu"].item() > 0
    losses["loss"].backward()
    assert model.compressor.confidence.weight.grad.abs().sum() > 0


def test_rsu_line_head_learns_the_whole_rsu_grid(small_dataset: Path) -> None:
    cfg = tiny_cfg({"rsu_line_head": True})
    view = MapDataset(V2IDataset(small_dataset, split="train"), cfg.network, "vi", augment=False)
    items = [view[0], view[1]]
    lines = items[0].target["rsu_lines"]
    assert lines.shape == (3, *cfg.network.rsu_bev.to_grid().shape) and 0 < float(lines.mean()) < 1
    model = build_network(cfg.network)
    outputs = forward_batch(model, collate(items))
    assert outputs[-1]["rsu_lines"].shape == (2, *lines.shape)
    losses = total_loss(cfg.loss, build_criterion(cfg.loss), outputs, [i.target for i in items])
    assert losses["loss_rsu_lines"].item() > 0
    losses["loss"].backward()
    assert model.rsu_line_head.weight.grad.abs().sum() > 0
    assert model.compressor.squeeze.weight.grad.abs().sum() > 0  # it reaches the RSU half
    # weight 0 turns the loss off; a network without the head has no such output
    off = cfg.loss.model_copy(update={"rsu_lines": 0.0})
    assert "loss_rsu_lines" not in total_loss(off, build_criterion(off), outputs, [i.target for i in items])
    assert "rsu_lines" not in forward_batch(build_network(tiny_cfg().network), collate(items))[-1]
    assert "rsu_lines" not in forward_batch(model.eval(), collate(items))[-1]  # the vehicle never runs it


def test_rsu_line_loss_reads_the_items_that_have_the_rsu(small_dataset: Path) -> None:
    cfg = tiny_cfg({"rsu_line_head": True})
    train_split = V2IDataset(small_dataset, split="train")
    alone = MapDataset(train_split, cfg.network, "v", augment=False)[0]  # no RSU
    helped = MapDataset(train_split, cfg.network, "vi", augment=False)[1]
    assert float(helped.target["rsu_lines"].sum()) > 0
    outputs = forward_batch(build_network(cfg.network), collate([alone, helped]))
    lines = outputs[-1]["rsu_lines"]
    assert lines.shape[0] == 1  # only the item with roadside images
    losses = total_loss(cfg.loss, build_criterion(cfg.loss), outputs, [alone.target, helped.target])
    weight = torch.tensor(cfg.loss.seg_pos_weight)
    expected = F.binary_cross_entropy_with_logits(lines, helped.target["rsu_lines"][None], pos_weight=weight)
    torch.testing.assert_close(losses["loss_rsu_lines"], cfg.loss.rsu_lines * expected)


def test_init_may_add_the_rsu_line_head_and_train_in_bf16(small_dataset: Path, tmp_path: Path) -> None:
    first = train(tiny_cfg(), small_dataset, tmp_path / "a", max_steps=1, progress=False)
    grown = tiny_cfg({"rsu_line_head": True}, train={**TINY["train"], "precision": "bf16"})
    second = train(grown, small_dataset, tmp_path / "b", max_steps=2, init=first, progress=False)
    stored = read_checkpoint(second)
    assert stored.meta["init_from"][-1]["added_modules"] == ["rsu_line_head"]
    assert any(k.startswith("rsu_line_head.") for k in stored.weights)
    assert all(v.dtype == torch.float32 for v in stored.weights.values() if v.is_floating_point())
    model = load_network(stored)  # the shipped form loads as any other
    assert model.rsu_line_head is not None and model.dense_dtype is None  # evaluation defaults to fp32
    with pytest.raises(CheckpointError, match=r"different network.*rsu_line_head"):
        train(tiny_cfg(), small_dataset, tmp_path / "c", max_steps=1, init=second, progress=False)


def test_init_may_add_the_ground_detail_and_training_reaches_it(small_dataset: Path, tmp_path: Path) -> None:
    first = train(tiny_cfg(), small_dataset, tmp_path / "a", max_steps=1, progress=False)
    grown = tiny_cfg({"ground_detail": {"width": 8}})
    second = train(grown, small_dataset, tmp_path / "b", max_steps=3, init=first, progress=False)
    stored = read_checkpoint(second)
    assert stored.meta["init_from"][-1]["added_modules"] == ["ground_detail"]
    state = stored.weights
    for side in ("rsu_detail", "ego_detail"):
        assert state[f"{side}.out.weight"].abs().sum() > 0  # started at zero, then learned
    model = load_network(stored)
    assert model.ego_detail is not None and model.rsu_detail is not None
    with pytest.raises(CheckpointError, match=r"different network.*ground_detail"):
        train(tiny_cfg(), small_dataset, tmp_path / "c", max_steps=1, init=second, progress=False)
