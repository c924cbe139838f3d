"""The recipe's plan for unfitted networks: recipes/paper-tables.yaml trains each row to one step
budget and fits and ships nothing."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.training.distributed import scaled_lr
from shared.training.recipe import Recipe, load_recipe, plan, result_of, stage_config


def test_paper_tables_rows_train_to_one_budget_and_fit_nothing(tmp_path: Path) -> None:
    recipe = load_recipe(Path("recipes/paper-tables.yaml"))
    steps = plan(recipe, tmp_path)
    names = [s.name for s in steps]
    assert names[0].startswith("generate tiny (seed 0")
    trains = [n for n in names if n.startswith("train ")]
    assert len(trains) == len(recipe.networks) and all("(150 steps)" in n for n in trains)
    assert not [n for n in names if n.startswith(("fit ", "ship ", "average "))]
    for name, net in recipe.networks.items():
        assert result_of(net, name, tmp_path) == tmp_path / name / "stage-1" / "model.pt"
        assert result_of(net, name, tmp_path) in [s.output for s in steps]


def test_a_fitted_network_still_needs_somewhere_to_end() -> None:
    tiny = load_recipe(Path("recipes/tiny.yaml"))
    net = tiny.networks["tiny-vi"]
    assert result_of(net, "tiny-vi", Path("out")) == Path("out/tiny-vi/fit-placement_scorer.pt")
    stage = {"name": "1", "data": "d", "config": "c", "epochs": 1, "steps": 0}
    with pytest.raises(ValueError, match="steps"):
        Recipe(
            datasets={"d": {"seed": 0}}, configs={"c": {}}, networks={"n": {"mode": "v", "stages": [stage]}}
        )


def test_the_paper_r18_recipe_trains_the_paper_network_at_the_paper_schedule(tmp_path: Path) -> None:
    recipe = load_recipe(Path("recipes/paper-r18.yaml"))
    names = [s.name for s in plan(recipe, tmp_path)]
    assert names[0].startswith("generate paper (seed 0")
    assert names[1] == "train vi-r18 stage 1 (39990 steps)"  # 10669 samples // 8 x 30 epochs
    net = recipe.networks["vi-r18"]
    cfg = stage_config(recipe, net, net.stages[0], bf16=True)
    assert cfg.network.image_size == (1080, 1920) and cfg.network.backbone.channels == 256
    assert cfg.train.precision == "bf16" and scaled_lr(cfg.train) == pytest.approx(2e-4 * 8**0.5)
