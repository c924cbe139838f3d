"""One-to-many matching (loss.one_to_many): a training-only query group against repeated GT."""

from __future__ import annotations

from pathlib import Path

import torch

from shared.data.loader import V2IDataset
from shared.model.config import load_model_config
from shared.model.inputs import collate
from shared.model.v2i_hd import build_model
from shared.training.average import average_checkpoints
from shared.training.checkpoint import load_model, read
from shared.training.data import MapDataset
from shared.training.train import build_criterion, forward_batch, repeated_targets, total_loss, train
from tests.test_training import TINY, tiny_cfg

O2M = {**TINY, "loss": {"one_to_many": {"instances": 12, "repeats": 3}}}


def o2m_cfg():
    return load_model_config("tiny", overrides=O2M)


def test_repeated_targets_copy_every_element() -> None:
    target = {
        "labels": torch.tensor([0, 2]),
        "points": torch.rand(2, 4, 2),
        "closed": torch.tensor([True, False]),
        "bev_mask": torch.zeros(3, 8, 8),
    }
    (out,) = repeated_targets([target], 3)
    assert out.keys() == {"labels", "points", "closed"}  # what the criterion reads
    assert out["labels"].tolist() == [0, 2, 0, 2, 0, 2]
    assert out["closed"].tolist() == [True, False] * 3
    torch.testing.assert_close(out["points"][4:], target["points"])


def test_the_extra_group_trains_the_shared_decoder_and_evaluation_skips_it(small_dataset: Path) -> None:
    cfg = o2m_cfg()
    view = MapDataset(V2IDataset(small_dataset, split="train"), cfg, "vi", augment=False)
    items = [view[0], view[1]]
    model = build_model(cfg)
    outputs = forward_batch(model, collate(items))
    n, nv = cfg.decoder.instances, cfg.decoder.points
    assert outputs[-1]["pred_points"].shape == (2, n, nv, 2)
    for o in outputs:
        assert o["o2m_points"].shape == (2, 12, nv, 2) and o["o2m_logits"].shape == (2, 12, 3)
    losses = total_loss(cfg, build_criterion(cfg), outputs, [i.target for i in items])
    assert losses["loss_o2m"].item() > 0
    others = sum(v for k, v in losses.items() if k not in ("loss", "loss_o2m"))
    torch.testing.assert_close(losses["loss"], others + losses["loss_o2m"])
    losses["loss_o2m"].backward()
    assert model.decoder.o2m_instance_embed.weight.grad.abs().sum() > 0
    assert model.decoder.layers[0].cross_attn.out.weight.grad.abs().sum() > 0  # shared layers learn
    assert model.decoder.instance_embed.weight.grad is None  # the groups do not see each other
    assert "o2m_logits" not in forward_batch(model.eval(), collate(items))[-1]
    off = load_model_config(
        "tiny", overrides={**O2M, "loss": {"one_to_many": {"instances": 12, "weight": 0.0}}}
    )
    assert "loss_o2m" not in total_loss(off, build_criterion(off), outputs, [i.target for i in items])


def test_init_seeds_the_group_from_the_trained_queries_and_drops_it_again(
    small_dataset: Path, tmp_path: Path
) -> None:
    first = train(tiny_cfg(), small_dataset, tmp_path / "a", max_steps=1, progress=False)
    second = train(o2m_cfg(), small_dataset, tmp_path / "b", max_steps=1, init=first, progress=False)
    trained = read(first)["model"]["decoder.instance_embed.weight"]  # (4, 2C)
    extra = read(second)["model"]["decoder.o2m_instance_embed.weight"]  # (12, 2C): three copies
    assert extra.shape[0] == 12
    # each copy starts next to its trained query (one step of training moved both a little)
    assert (extra - trained.repeat(3, 1)).abs().mean() < 0.2 * trained.abs().mean()
    model, _ = load_model(second)
    assert model.decoder.o2m_instance_embed is not None
    third = train(tiny_cfg(), small_dataset, tmp_path / "c", max_steps=1, init=second, progress=False)
    assert not any(k.startswith("decoder.o2m_instance_embed") for k in read(third)["model"])
    # a group of another size is seeded afresh, not refused
    other = load_model_config("tiny", overrides={**TINY, "loss": {"one_to_many": {"instances": 8}}})
    fourth = train(other, small_dataset, tmp_path / "d", max_steps=1, init=second, progress=False)
    assert read(fourth)["model"]["decoder.o2m_instance_embed.weight"].shape[0] == 8


def test_an_average_leaves_the_training_only_group_out(small_dataset: Path, tmp_path: Path) -> None:
    plain = train(tiny_cfg(), small_dataset, tmp_path / "a", max_steps=1, progress=False)
    grouped = train(o2m_cfg(), small_dataset, tmp_path / "b", max_steps=1, init=plain, progress=False)
    for order in ([grouped, plain], [plain, grouped]):
        out = average_checkpoints(order, tmp_path / "soup.pt", "test")
        assert not any(k.startswith("decoder.o2m_instance_embed") for k in read(out)["model"])
        model, _ = load_model(out)
        assert model.decoder.o2m_instance_embed is None and model.cfg.loss.one_to_many.instances == 0
