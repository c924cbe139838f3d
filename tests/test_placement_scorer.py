"""Scores after placement: the refiners' cues, the features, the per-class fit and the re-ranking."""

from __future__ import annotations

import numpy as np
import torch

from shared.map_elements import MapClass, MapElement
from shared.pipeline.placement_scorer import PlacementScorer, placement_features
from shared.pipeline.strip_refiner import offsets, placement_cues
from shared.training.fit_placement_scorer import PlacementRows, fit, grades_of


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
    scorer = PlacementScorer()
    with torch.no_grad():  # score = sigmoid(logit - 4 spread): the spread decides
        scorer.weight[:, 0] = 1.0
        scorer.weight[:, 2] = -4.0
    items = [(line(0.0), 0.9), (line(1.0), 0.8), (line(2.0), 0.1)]
    cues = torch.tensor([[1.0, 1.0], [1.0, 0.0]])  # the third was not placed
    out = scorer.rescored(items, cues)
    assert [e.points[0, 1] for e, _ in out] == [1.0, 0.0, 2.0]
    np.testing.assert_allclose([s for _, s in out], [0.8, 1 / (1 + np.exp(-(np.log(9) - 4))), 0.1], rtol=1e-5)
