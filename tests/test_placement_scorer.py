"""Scores after placement: the refiners' cues, the features, the per-class fit, the re-ranking,
and `v2i rescore-placed` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from shared.cli import main
from shared.map_elements import MapClass, MapElement
from shared.model.config import CrossingsConfig, PlacementScorerConfig, RefinerConfig
from shared.model.placement_scorer import placement_features
from shared.model.refiner import offsets, placement_cues
from shared.model.v2i_hd import build_model
from shared.training.average import average_checkpoints
from shared.training.checkpoint import load_model, read
from shared.training.evaluate import run_evaluation
from shared.training.placement_scores import PlacementRows, fit, grades_of, rescore_placed_checkpoint
from shared.training.refine import refine_checkpoint
from shared.training.refine_crossings import refine_crossings_checkpoint
from shared.training.train import train
from tests.test_training import tiny_cfg


def line(y: float, cls: MapClass = MapClass.DIVIDER) -> MapElement:
    return MapElement(cls, np.stack([np.linspace(0.0, 10.0, 11), np.full(11, y)], axis=1))


def test_placement_cues_tell_a_peaked_strip_from_a_flat_or_unseen_one() -> None:
    along = offsets(1.0, 0.1)  # (21,)
    peaked = torch.zeros(21)
    peaked[10] = 1.0
    flat = torch.full((21,), 1 / 21)
    prob = torch.stack([peaked.expand(4, 21), flat.expand(4, 21), flat.expand(4, 21)])  # (3, 4, 21)
    seen = torch.tensor([[True] * 4, [True, True, False, False], [False] * 4])
    cues = placement_cues(prob, along, seen)
    torch.testing.assert_close(cues[:, 0], torch.tensor([1.0, 0.5, 0.0]))
    assert cues[0, 1] < 1e-6  # all mass on one offset
    torch.testing.assert_close(cues[1, 1], (along**2).mean().sqrt())  # a uniform strip's spread
    assert cues[2, 1] == 0  # nothing seen: no spread to tell


def test_features_drop_the_cues_of_an_element_no_refiner_placed() -> None:
    scores = torch.tensor([0.5, 0.9, 1.0])
    cues = torch.tensor([[0.8, 0.3], [0.6, 0.2], [1.0, 0.1]])
    features = placement_features(scores, cues, torch.tensor([True, True, False]))
    torch.testing.assert_close(features[:2, 1:3], cues[:2])
    assert features[0, 0] == 0 and features[1, 0] > 2 and torch.isfinite(features[2, 0])
    assert features[2, 1:].tolist() == [0.0, 0.0, 1.0] and features[:2, 3].tolist() == [0.0, 0.0]


def test_grades_count_the_thresholds_within_which_an_element_lies_of_its_class() -> None:
    gt = [line(0.0), line(5.0, MapClass.STOP_LINE)]
    grades = grades_of([line(0.0), line(0.3), line(0.7), line(3.0), line(5.0, MapClass.PED_CROSSING)], gt)
    np.testing.assert_allclose(grades, [1.0, 2 / 3, 1 / 3, 0.0, 0.0])


def synthetic_rows(count: int, seed: int = 0) -> tuple[PlacementRows, np.ndarray]:
    """Dividers whose chamfer distance grows with the strips' spread, their scores only loosely
    tied to it -> the rows and the true distances."""
    g = np.random.default_rng(seed)
    spread = g.uniform(0.05, 1.0, count)
    distance = spread * g.uniform(0.5, 1.5, count)
    score = 1 / (1 + np.exp(-(g.normal(0, 1, count) - distance)))
    cues = torch.from_numpy(np.stack([np.ones(count), spread], 1)).float()
    features = placement_features(torch.from_numpy(score).float(), cues, torch.ones(count, dtype=torch.bool))
    grades = torch.from_numpy((distance[:, None] < np.array([0.2, 0.5, 1.0])).mean(1)).float()
    return PlacementRows(features, torch.full((count,), MapClass.DIVIDER.index), grades), distance


def test_fit_learns_that_a_spread_placement_lies_further_from_its_gt() -> None:
    rows, distance = synthetic_rows(2000)
    scorer, losses = fit(rows)
    k = MapClass.DIVIDER.index
    assert scorer.weight[k, 2] < 0 < scorer.weight[k, 0]  # wider strips, lower score; the score still counts
    assert set(losses) == {"divider"}
    test, d = synthetic_rows(2000, seed=1)
    new = scorer(test.features, test.classes).detach().numpy()
    rank = lambda s: np.corrcoef(np.argsort(np.argsort(s)), np.argsort(np.argsort(-d)))[0, 1]  # noqa: E731
    assert rank(new) > rank(test.features[:, 0].numpy()) + 0.2  # ranks by distance far better than the score
    assert torch.equal(scorer.weight[MapClass.STOP_LINE.index], torch.zeros(4))  # no rows: untouched


def test_rescored_frames_are_ranked_again_by_the_new_scores() -> None:
    cfg = tiny_cfg().model_copy(update={"placement_scorer": PlacementScorerConfig(fitted=True)})
    model = build_model(cfg)
    with torch.no_grad():  # score = sigmoid(logit - 4 spread): the spread decides
        model.placement_scorer.weight[:, 0] = 1.0
        model.placement_scorer.weight[:, 2] = -4.0
    items = [(line(0.0), 0.9), (line(1.0), 0.8), (line(2.0), 0.1)]
    cues = torch.tensor([[1.0, 1.0], [1.0, 0.0]])  # the third was not placed
    out = model.placement_scorer.rescored(items, cues)
    assert [e.points[0, 1] for e, _ in out] == [1.0, 0.0, 2.0]
    np.testing.assert_allclose([s for _, s in out], [0.8, 1 / (1 + np.exp(-(np.log(9) - 4))), 0.1], rtol=1e-5)


def vectors(out_dir: Path) -> list:
    return json.loads((out_dir / "predictions.json").read_text())["frames"]


def test_rescore_placed_writes_a_checkpoint_that_scores_with_it(small_dataset: Path, tmp_path: Path) -> None:
    ckpt = train(tiny_cfg(), small_dataset, tmp_path / "run", max_steps=2, progress=False)
    with pytest.raises(ValueError, match="no fitted refiner"):
        rescore_placed_checkpoint(ckpt, [small_dataset], tmp_path / "x.pt", "t", progress=False)
    refined = tmp_path / "refined.pt"
    refine_checkpoint(
        ckpt, [small_dataset], refined, "t", RefinerConfig(width=4, points=6), steps=2, stride=1,
        match_m=1e3, progress=False,
    )  # fmt: skip
    both = tmp_path / "both.pt"
    refine_crossings_checkpoint(
        refined, [small_dataset], both, "t", CrossingsConfig(width=4, points=6), steps=2, stride=1,
        match_m=1e3, progress=False,
    )  # fmt: skip
    out = tmp_path / "placed.pt"
    fitted = rescore_placed_checkpoint(
        both, [small_dataset], out, "test", top_k=0, passes=2, crossing_passes=3,
        fill_unsure=[MapClass.DIVIDER], stride=1, progress=False,
    )  # fmt: skip
    assert fitted["modes"] == ["vi", "v"] and fitted["top_k"] == 0 and fitted["elements"] > 0
    assert (fitted["passes"], fitted["crossing_passes"], fitted["fill_unsure"]) == (2, 3, ["divider"])
    model, meta = load_model(out)
    assert model.placement_scorer is not None and model.cfg.refiner.top_k == 0
    assert (model.cfg.refiner.passes, model.refiner.passes) == (2, 2)  # how the service places
    assert model.cfg.refiner.fill_unsure == [MapClass.DIVIDER] and model.refiner.fill_unsure == (
        MapClass.DIVIDER,
    )
    assert (model.cfg.crossings.passes, model.crossings.passes) == (3, 3)
    assert meta["placement_scorer"]["elements"] == fitted["elements"]
    assert model.placement_scorer.weight.abs().sum() > 0
    original, _ = load_model(both)
    for key, value in original.state_dict().items():  # everything else is unchanged
        torch.testing.assert_close(model.state_dict()[key], value, msg=key)
    after = run_evaluation(out, small_dataset, "vi", tmp_path / "after", pictures=0, progress=False)
    run_evaluation(
        both, small_dataset, "vi", tmp_path / "before", pictures=0, refine_top_k=0,
        placement={"passes": 2, "crossing_passes": 3, "fill_unsure": [MapClass.DIVIDER]}, progress=False,
    )  # fmt: skip
    assert after["placement_rescored"] and after["refine_passes"] == {"strips": 2, "crossings": 3}
    assert after["fill_unsure"] == ["divider"]
    for a, b in zip(vectors(tmp_path / "after"), vectors(tmp_path / "before"), strict=True):
        key = lambda v: json.dumps(v["pts"])  # noqa: E731
        assert sorted(map(key, a["vectors"])) == sorted(map(key, b["vectors"]))  # the same placements
        scores = [v["score"] for v in a["vectors"]]
        assert scores == sorted(scores, reverse=True)  # ranked again
        assert scores != [v["score"] for v in b["vectors"]]
    # a fine-tune or an average starts from the network, not from its fitted scores
    again = train(tiny_cfg(), small_dataset, tmp_path / "again", max_steps=1, init=out, progress=False)
    assert load_model(again)[0].placement_scorer is None
    soup = average_checkpoints([out, ckpt], tmp_path / "soup.pt", "test")
    assert load_model(soup)[0].placement_scorer is None and not any(
        k.startswith("placement_scorer.") for k in read(soup)["model"]
    )


def test_training_refuses_a_fitted_placement_scorer(small_dataset: Path, tmp_path: Path) -> None:
    cfg = tiny_cfg().model_copy(update={"placement_scorer": PlacementScorerConfig(fitted=True)})
    with pytest.raises(ValueError, match="rescore-placed"):
        train(cfg, small_dataset, tmp_path / "run", max_steps=1, progress=False)


def test_cli_rescore_placed_reports_bad_input_in_one_line(
    small_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["rescore-placed", "--checkpoint", str(tmp_path / "missing.pt"), "--data", str(small_dataset)]
    assert main([*args, "--out", str(tmp_path / "o.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "missing.pt" in err and "\n" not in err
    for option in ("--top-k", "--passes", "--crossing-passes"):
        with pytest.raises(SystemExit):  # argparse: a count below the least it takes
            main([*args, "--out", str(tmp_path / "o.pt"), option, "-1" if option == "--top-k" else "0"])
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert option in err and "expected" in err


def test_set_placement_changes_how_the_refiners_place_and_refuses_bad_settings() -> None:
    update = {"refiner": RefinerConfig(width=4, points=6), "crossings": CrossingsConfig(width=4, points=6)}
    model = build_model(tiny_cfg().model_copy(update=update))
    model.set_placement(passes=3)
    assert (model.cfg.refiner.passes, model.refiner.passes) == (3, 3)
    assert (model.cfg.crossings.passes, model.crossings.passes) == (1, 1)  # None keeps a setting
    assert model.cfg.refiner.top_k == RefinerConfig().top_k
    model.set_placement(top_k=0, crossing_passes=2, fill_unsure=[MapClass.STOP_LINE])
    assert (model.cfg.refiner.top_k, model.cfg.refiner.passes, model.crossings.passes) == (0, 3, 2)
    assert model.refiner.fill_unsure == (MapClass.STOP_LINE,) and model.cfg.refiner.fill_unsure == [
        "stop_line"
    ]
    for bad, says in (({"top_k": -1}, "top_k must be >= 0"), ({"crossing_passes": 0}, "passes must be >= 1")):
        with pytest.raises(ValueError, match=says):
            model.set_placement(**bad)
