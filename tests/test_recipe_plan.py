"""The recipe's plan for unfitted networks: recipes/paper-tables.yaml trains each row to one step
budget and fits and ships nothing."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.training.recipe import Recipe, load_recipe, plan, result_of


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
