"""`v2i recipe`: the shipped checkpoints' recipe, run end to end at a few steps (make checkpoints-smoke)."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from shared.checkpoint import load_pipeline, read_checkpoint
from shared.cli import main
from shared.pipeline.config import PROFILE_NAMES
from shared.training.evaluate import run_evaluation
from shared.training.fit import HEADS
from shared.training.recipe import load_recipe, plan, stage_config

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "tiny.yaml"


def test_the_recipe_runs_end_to_end_and_resumes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "smoke"
    assert main(["recipe", str(RECIPE), "--smoke", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    steps = plan(load_recipe(RECIPE), out, smoke=True)
    assert f"0 of {len(steps)} steps already done" in printed and "ETA" in printed
    for name in ("tiny-vi", "tiny-v"):
        shipped = read_checkpoint(out / "shipped" / f"{name}.pt")
        assert all(getattr(shipped.heads, h) for h in HEADS) and set(shipped.profiles) == set(PROFILE_NAMES)
        assert shipped.meta["averaged_from"] if "averaged_from" in shipped.meta else shipped.meta["fit"]
    vi = read_checkpoint(out / "shipped" / "tiny-vi.pt")
    assert vi.trained_mode == "vi-dropout" and vi.heads.tile_m == 0.2 and vi.network.rsu_line_head
    assert read_checkpoint(out / "shipped" / "tiny-v.pt").trained_mode == "v"
    # the lineage is the recipe's: twelve stages, each started from the one before
    lineage = read_checkpoint(out / "tiny-vi" / "stage-12" / "model.pt").meta["init_from"]
    assert [Path(s["checkpoint"]).parent.name for s in lineage] == [f"stage-{i}" for i in range(1, 12)]
    metrics = run_evaluation(
        out / "shipped" / "tiny-vi.pt",
        out / "data" / "tiny",
        "vi",
        tmp_path / "eval",
        pictures=0,
        progress=False,
    )
    assert metrics["pipeline"] == vi.profiles["default"].model_dump(mode="json")
    load_pipeline(out / "shipped" / "tiny-v.pt", "full")
    # killed after the last fit of one network: only what is missing runs again
    (out / "tiny-v" / "fit-placement_scorer.pt").unlink()
    assert main(["recipe", str(RECIPE), "--smoke", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"{len(steps) - 2} of {len(steps)} steps already done" in printed
    assert "] fit tiny-v placement scorer" in printed and "] ship tiny-v" in printed
    assert "] train" not in printed


def test_a_stage_takes_its_config_and_bad_recipes_are_named(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    recipe = load_recipe(RECIPE)
    net = recipe.networks["tiny-vi"]
    last = stage_config(recipe, net, net.stages[-1], bf16=False)
    assert (last.loss.seg, last.train.lr, last.train.epochs, last.train.mode) == (3.0, 5e-5, 1, "vi-dropout")
    assert last.train.precision == "fp32" and last.network.ground_detail.width == 32  # no native bf16: fp32
    assert stage_config(recipe, net, net.stages[-1], bf16=True).train.precision == "bf16"
    raw = yaml.safe_load(RECIPE.read_text())
    raw["networks"]["tiny-v"]["stages"][0]["data"] = "tiny-nowhere"
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(raw))
    assert main(["recipe", str(bad), "--smoke", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {bad}") and "no dataset 'tiny-nowhere'" in err and "\n" not in err
    assert not (tmp_path / "o").exists()
