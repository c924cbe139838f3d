"""`v2i fit`: the heads after the network, fitted in their order, and the profiles that run them."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

from shared.checkpoint import CheckpointError, load_pipeline, read_checkpoint, read_payload
from shared.cli import main
from shared.map_elements import MapClass
from shared.pipeline.config import PipelineConfig
from shared.pipeline.map_memory import MapMemoryConfig
from shared.training.average import average_checkpoints
from shared.training.evaluate import run_evaluation
from shared.training.fit import HEADS, FitConfig, fit_heads
from shared.training.train import train
from tests.test_training import TINY, tiny_cfg

DEFAULT = PipelineConfig(place_top_k=4, crossing_passes=1, strip_passes=1, placement_scores=True)
FULL = PipelineConfig(
    crossing_passes=2,
    strip_passes=2,
    fill_unsure=(MapClass.DIVIDER,),
    placement_scores=True,
    memory=MapMemoryConfig(),
)
# a few steps of each head: what is tested is the wiring, not the fit (a network two steps old
# places nothing near the GT: every element within 1 km counts as an example)
QUICK = {
    "rescorer": {"head": {"hidden": 8}, "steps": 5, "every": 1},
    "strip_refiner": {"head": {"width": 4}, "steps": 2, "every": 1, "match_m": 1e3},
    "crossing_refiner": {"head": {"width": 4}, "steps": 2, "every": 1, "match_m": 1e3},
    "placement_scorer": {"steps": 5, "every": 1},
    "profiles": {"default": DEFAULT, "full": FULL},
}


@pytest.fixture(scope="module")
def trained(small_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return train(
        tiny_cfg(), small_dataset, tmp_path_factory.mktemp("fit") / "run", max_steps=2, progress=False
    )


def test_fit_fits_every_head_in_order_and_keeps_the_network(
    trained: Path, small_dataset: Path, tmp_path: Path
) -> None:
    out = tmp_path / "fitted.pt"
    records = fit_heads(trained, [small_dataset], out, FitConfig(**QUICK), progress=False)
    assert list(records) == list(HEADS)
    assert all(r["modes"] == ["vi", "v"] for r in records.values())  # a vi-dropout network: both inputs
    assert records["strip_refiner"]["elements"] > 0 and records["placement_scorer"]["profile"] == "full"
    fitted, original = read_checkpoint(out), read_checkpoint(trained)
    assert fitted.heads.rescorer.hidden == 8 and fitted.heads.strip_refiner.width == 4
    assert fitted.heads.crossing_refiner is not None and fitted.heads.placement_scorer
    assert fitted.profiles == {"default": DEFAULT, "full": FULL} and set(fitted.meta["fit"]) == set(HEADS)
    for key, value in original.weights.items():  # only heads learn
        torch.testing.assert_close(fitted.weights[key], value, msg=key)
    for profile in ("default", "full"):
        metrics = run_evaluation(
            out, small_dataset, "vi", tmp_path / profile, pictures=1, progress=False, profile=profile
        )
        assert metrics["pipeline"] == FitConfig(**QUICK).profiles[profile].model_dump(mode="json")
    assert list((tmp_path / "default").glob("*.png"))


def test_fit_from_a_head_keeps_those_before_it(trained: Path, small_dataset: Path, tmp_path: Path) -> None:
    first = tmp_path / "first.pt"
    fit_heads(trained, [small_dataset], first, FitConfig(**QUICK), progress=False)
    again = tmp_path / "again.pt"
    cfg = FitConfig(**{**QUICK, "strip_refiner": {**QUICK["strip_refiner"], "steps": 3}})
    records = fit_heads(first, [small_dataset], again, cfg, start="strip_refiner", progress=False)
    assert list(records) == ["strip_refiner", "crossing_refiner", "placement_scorer"]
    a, b = read_checkpoint(first), read_checkpoint(again)
    for key, value in a.head_weights.items():
        if key.startswith("rescorer."):
            assert torch.equal(b.head_weights[key], value), key
    assert (
        b.meta["fit"]["rescorer"] == a.meta["fit"]["rescorer"]
        and b.meta["fit"]["strip_refiner"]["steps"] == 3
    )
    # a head whose earlier heads are not fitted cannot be fitted: the order is the fit's soundness
    with pytest.raises(CheckpointError, match=r"has no rescorer \(fit it first: v2i fit --from rescorer\)"):
        fit_heads(trained, [small_dataset], tmp_path / "no.pt", cfg, start="crossing_refiner", progress=False)
    last = trained.parent / "last.pt"  # resumable state: never overwritten by the fitted form
    with pytest.raises(ValueError, match="training checkpoint"):
        fit_heads(last, [small_dataset], last, cfg, progress=False)


def test_a_profile_needs_its_heads_and_fine_tunes_drop_them(
    trained: Path, small_dataset: Path, tmp_path: Path
) -> None:
    with pytest.raises(ValueError, match="placement_scores reads how sure the refiners were"):
        PipelineConfig(placement_scores=True)
    # fitted part of the way, a file carries only the profiles its heads can run
    part = tmp_path / "part.pt"
    fitted = fit_heads(trained, [small_dataset], part, FitConfig(**QUICK), stop="rescorer", progress=False)
    assert list(fitted) == ["rescorer"]
    pipeline, ckpt = load_pipeline(part)
    assert not ckpt.profiles and ckpt.heads.strip_refiner is None
    assert pipeline.cfg == PipelineConfig(scores="rescorer")  # its kept pairs, by its own scores
    only_scores = tmp_path / "scores.pt"
    cfg = FitConfig(
        **{**QUICK, "profiles": {"default": PipelineConfig()}, "placement_scorer": {"profile": "default"}}
    )
    assert list(fit_heads(trained, [small_dataset], only_scores, cfg, stop="rescorer", progress=False)) == [
        "rescorer"
    ]
    pipeline, ckpt = load_pipeline(only_scores)
    assert pipeline.cfg.scores == "rescorer" and list(ckpt.profiles) == ["default"]
    with pytest.raises(CheckpointError, match="has no profile 'full'"):
        load_pipeline(only_scores, "full")
    with pytest.raises(ValueError, match="--to rescorer comes before --from strip_refiner"):
        fit_heads(
            only_scores, [small_dataset], tmp_path / "x.pt", cfg, start="strip_refiner", stop="rescorer"
        )
    # a fine-tune or an average starts from the network, not from heads fitted to another's outputs
    again = train(
        tiny_cfg(), small_dataset, tmp_path / "again", max_steps=1, init=only_scores, progress=False
    )
    assert read_checkpoint(again).heads == read_checkpoint(trained).heads
    soup = average_checkpoints([only_scores, trained], tmp_path / "soup.pt", "test")
    assert not read_checkpoint(soup).head_weights and not read_checkpoint(soup).profiles


def test_a_vehicle_only_network_fits_without_the_rsu(small_dataset: Path, tmp_path: Path) -> None:
    v = train(
        tiny_cfg(train={**TINY["train"], "mode": "v"}),
        small_dataset,
        tmp_path / "v",
        max_steps=1,
        progress=False,
    )
    tile = {**QUICK, "strip_refiner": {**QUICK["strip_refiner"], "head": {"width": 4, "rsu_tile_m": 0.5}}}
    with pytest.raises(ValueError, match="trained vehicle-only"):
        fit_heads(v, [small_dataset], tmp_path / "t.pt", FitConfig(**tile), progress=False)
    records = fit_heads(v, [small_dataset], tmp_path / "v.pt", FitConfig(**QUICK), progress=False)
    assert all(r["modes"] == ["v"] for r in records.values())


def test_cli_fit_reports_bad_input_in_one_line(
    trained: Path, small_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = [
        "fit",
        "--checkpoint",
        str(trained),
        "--data",
        str(small_dataset),
        "--out",
        str(tmp_path / "o.pt"),
    ]

    def one_line_error(argv: list[str], *expected: str) -> None:
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and all(e in err for e in expected), err
        assert not (tmp_path / "o.pt").exists()

    one_line_error([*args[:2], str(tmp_path / "missing.pt"), *args[3:]], "missing.pt")
    one_line_error([*args[:4], str(tmp_path / "nowhere"), *args[5:]], "nowhere")
    one_line_error([*args, "--device", "bogus"], "--device 'bogus'")
    bad = tmp_path / "fit.yaml"
    bad.write_text(yaml.safe_dump({"rescorer": {"steps": 0}}))
    one_line_error([*args, "--config", str(bad)], "fit.yaml", "rescorer.steps")
    bad.write_text(yaml.safe_dump({"profiles": {"full": {}}}))
    one_line_error([*args, "--config", str(bad)], "a 'default' profile is required")
    misfit = tmp_path / "misfit.pt"  # weights that do not fit the file's own config
    payload = read_payload(trained)
    payload["network"]["config"]["decoder"]["layers"] += 1
    torch.save(payload, misfit)
    one_line_error([*args[:2], str(misfit), *args[3:]], f"{misfit}: network weights do not fit")
    good = tmp_path / "quick.yaml"
    good.write_text(yaml.safe_dump(FitConfig(**QUICK).model_dump(mode="json")))
    assert main([*args, "--config", str(good)]) == 0
    assert "placement_scorer" in capsys.readouterr().out and (tmp_path / "o.pt").is_file()
