"""Scores after placement: how likely each element is to lie on its GT once the refiners placed it.

The rescorer (shared/pipeline/rescorer.py) scores the decoder's elements before the refiners move
them, so it cannot know which placements the images pinned down. The refiners can: where a
strip's probability over the offsets is peaked, the marking was found; where it is flat, or no
camera saw the element, the placement is the decoder's guess. That spread ranks an element's
chamfer distance to the GT about as well as its score does, and the two together rank better
than either.

So per class, a logistic regression over four numbers per element: the logit of its score, the
share of its points a camera sees, the mean spread of the strips there (``placement_cues``), and
whether the refiners placed it at all (a frame's elements past the profile's ``place_top_k`` keep
the decoder's placement). Fitted after the refiners (``v2i fit``,
shared/training/fit_placement_scorer.py) on the network's own
refined elements for datasets it never trained on; the target is the share of the evaluation
thresholds within which the element lies of a GT element of its class. Shapes: elements E,
classes K, features F.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from shared.map_elements import CLASSES, MapElement

NUM_FEATURES = 4  # logit of the score, seen share, spread (m), not placed
EPS = 1e-6  # scores are clamped this far from 0 and 1 before their logit


def placement_features(scores: Tensor, cues: Tensor, placed: Tensor) -> Tensor:
    """scores (E,) in (0, 1), cues (E, 2) (``placement_cues``: seen share, spread m), placed (E,)
    bool -> (E, F) features; an element the refiners did not place has no cues (zero)."""
    logit = scores.clamp(EPS, 1 - EPS).logit()
    cues = cues * placed[:, None]
    return torch.cat([logit[:, None], cues, (~placed).float()[:, None]], dim=1)


def frame_features(items: list[tuple[MapElement, float]], cues: Tensor) -> tuple[Tensor, Tensor]:
    """One frame's (element, score) pairs, the first len(cues) of them placed with these
    (len(cues), 2) cues -> (E, F) ``placement_features`` and (E,) class indices."""
    n = len(items)
    scores = torch.tensor([s for _, s in items], dtype=torch.float32)
    full = torch.zeros(n, 2)
    full[: len(cues)] = cues
    features = placement_features(scores, full, torch.arange(n) < len(cues))
    return features, torch.tensor([e.cls.index for e, _ in items], dtype=torch.long)


class PlacementScorer(nn.Module):
    """(E, F) features, classes (E,) -> (E,) logits of the placement's grade, one linear model per
    class (weights in the features' own units)."""

    def __init__(self) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(len(CLASSES), NUM_FEATURES))
        self.bias = nn.Parameter(torch.zeros(len(CLASSES)))

    def forward(self, features: Tensor, classes: Tensor) -> Tensor:
        return (features * self.weight[classes]).sum(1) + self.bias[classes]

    @torch.no_grad()
    def rescored(self, items: list[tuple[MapElement, float]], cues: Tensor) -> list[tuple[MapElement, float]]:
        """``frame_features``' input -> the pairs with their new scores in (0, 1), best first."""
        if not items:
            return []
        new = self.forward(*frame_features(items, cues)).sigmoid().tolist()
        return sorted(((e, s) for (e, _), s in zip(items, new, strict=True)), key=lambda pair: -pair[1])
