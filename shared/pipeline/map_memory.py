"""Map memory: a drive's earlier vector maps carried into the current frame with the ego motion.

The decoder sees one frame. On the approach it places the crossings and stop lines ahead well
and inside the intersection, where the ground lies beside and behind it, far worse, although it
mapped that same ground a few frames before. The memory keeps each frame's own predictions
in the world frame; at the next frames it moves them into the ego frame with the poses
(odometry the vehicle has anyway), clips them to the BEV, multiplies their scores by
``decay`` per frame of age and adds those that no current prediction of the same class already
covers (chamfer distance under ``merge_m``). A current prediction that a remembered one does
cover is confirmed by it: seen in two frames, it is likelier a true element, so its score rises
(``confirm``: at 1, the two scores combine as independent evidence, 1 - (1 - s)(1 - r)); and its
points move to the score-weighted mean of its own and the remembered ones' (``fuse``), which
averages out some of each frame's placement noise. Only predictions
scoring ``min_score`` or more are remembered or cover a remembered one: the top-k tail below it
would cost chamfer comparisons by the hundred per frame and add almost nothing. Only what the vehicle itself
predicted earlier is used, never a later frame, so it runs live as it runs in evaluation.
Only the full profile runs it: the paper and the chamfer-AP literature score single frames.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.geometry.bev import BevGrid
from shared.geometry.pose import Pose
from shared.map_elements import MapElement, clip_elements
from shared.metrics.chamfer_ap import FrameVectors, chamfer_scores, resample_elements

MERGE_POINTS = 20  # points per element when comparing a remembered element to the current ones


class MapMemoryConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    decay: float = Field(0.8, gt=0, lt=1, description="score factor per frame of age")
    merge_m: float = Field(
        1.0,
        ge=0,
        description="a remembered element within this chamfer (m) of a current one of its class is dropped",
    )
    frames: int = Field(10, ge=1, description="how many earlier frames are remembered")
    min_score: float = Field(
        0.05, ge=0, lt=1, description="a frame remembers its predictions scoring at least this"
    )
    # confirm and fuse were chosen on data/tune20's val split (git show 92358b4:docs/RESULTS.md), not the
    # report sets
    confirm: float = Field(
        1.0,
        ge=0,
        le=1,
        description="a current element covered by a remembered one scoring r gets 1 - (1 - s)(1 - confirm r)",
    )
    fuse: float = Field(
        0.5,
        ge=0,
        description="weight of each covering remembered element, times its score, in the point mean "
        "that places a current one (its own weight: its score; 0: kept as predicted)",
    )


def to_world(element: MapElement, world_from_ego: Pose) -> MapElement:
    """An ego-frame element on its ground plane (z = 0) -> its 3-D world points."""
    ground = np.column_stack([element.points[:, :2], np.zeros(len(element.points))])
    return MapElement(element.cls, world_from_ego.transform_points(ground))


class MapMemory:
    """One drive's memory: ``step`` each frame in order; ``reset`` when a new drive starts."""

    def __init__(self, cfg: MapMemoryConfig, bev: BevGrid) -> None:
        self.cfg, self.bev = cfg, bev
        # (frame index, elements with 3-D world points, scores) of the remembered frames
        self.past: deque[tuple[int, list[MapElement], np.ndarray]] = deque(maxlen=cfg.frames)

    def reset(self) -> None:
        self.past.clear()

    def remembered(self, ego_from_world: Pose, index: int) -> tuple[list[MapElement], list[float]]:
        """The earlier frames' elements in frame ``index``'s ego frame, clipped, with their scores
        decayed by their age in frames (a dropped frame still ages them)."""
        elements, scores = [], []
        for then, world, frame_scores in self.past:
            age = index - then
            if not 0 < age <= self.cfg.frames:
                continue
            factor = self.cfg.decay**age
            for element, score in zip(world, frame_scores, strict=True):
                ego = MapElement(element.cls, ego_from_world.transform_points(element.points)[:, :2])
                pieces = clip_elements([ego], self.bev.x_range, self.bev.y_range)
                elements += pieces
                scores += [float(score) * factor] * len(pieces)
        return elements, scores

    def step(self, world_from_ego: Pose, frame: FrameVectors, index: int) -> FrameVectors:
        """Frame ``index``'s predictions (ego frame) -> them, confirmed by the remembered ones that
        cover them, plus the uncovered remembered ones. Compared class by class: elements of
        different classes never cover each other."""
        own_scores = np.asarray(frame.scores, dtype=np.float64)
        carried, carried_scores = self.remembered(world_from_ego.inverse(), index)
        memory = np.asarray(carried_scores)
        elements, scores = list(frame.elements), own_scores.copy()
        added: list[int] = []
        for cls in {e.cls for e in carried}:
            theirs = np.array([j for j, e in enumerate(carried) if e.cls == cls])
            theirs = theirs[np.argsort(-memory[theirs], kind="stable")]  # best first
            remembered = resample_elements([carried[j] for j in theirs], MERGE_POINTS)  # (R, P, 2)
            # a current guess scoring 0.001 does not stand in for a remembered element at 0.3
            mine = [i for i, e in enumerate(elements) if e.cls == cls and own_scores[i] >= self.cfg.min_score]
            points = resample_elements([elements[i] for i in mine], MERGE_POINTS)  # (M, P, 2)
            d = -chamfer_scores(points, remembered) if mine else np.zeros((0, len(theirs)))  # (M, R)
            added += theirs[self.uncovered(remembered, d)].tolist()
            for row, i in enumerate(mine):
                elements[i], scores[i] = self.confirmed(
                    elements[i], points[row], own_scores[i], d[row], remembered, memory[theirs]
                )
        elements += [carried[j] for j in sorted(added, key=lambda j: -memory[j])]
        scores = np.concatenate([scores, np.sort(memory[added])[::-1]])
        # remember what this frame predicted itself, not what it inherited: ages stay honest; and
        # only its confident part, which is what can still rank above the next frames' own
        keep = np.flatnonzero(own_scores >= self.cfg.min_score)
        # the ground points in 3-D: a pitched or rolled ego pose puts them off the world's z = 0
        world = [to_world(frame.elements[i], world_from_ego) for i in keep]
        self.past.append((index, world, own_scores[keep]))
        return FrameVectors(frame.token, elements, scores)

    def uncovered(self, remembered: np.ndarray, d: np.ndarray) -> np.ndarray:
        """One class: remembered (R, P, 2) best first, d (M, R) chamfer of the confident current
        elements to them -> indices into R to add: those no current element and no better one
        already added lies within merge_m of."""
        if self.cfg.merge_m == 0:
            return np.arange(len(remembered))
        covered = (d < self.cfg.merge_m).any(axis=0)
        near = -chamfer_scores(remembered, remembered) < self.cfg.merge_m  # (R, R)
        kept: list[int] = []
        for j in range(len(remembered)):
            if not covered[j] and not near[j, kept].any():
                kept.append(j)
        return np.array(kept, dtype=int)

    def confirmed(
        self,
        element: MapElement,
        points: np.ndarray,
        score: float,
        d: np.ndarray,
        remembered: np.ndarray,
        memory: np.ndarray,
    ) -> tuple[MapElement, float]:
        """A confident current element, its points (P, 2) resampled, its score, its chamfer (R,)
        to its class's remembered elements (R, P, 2) scoring memory (R,) -> the element placed
        at the score-weighted point mean of itself and those within merge_m (``fuse``), and its
        score raised by the best of them (``confirm``)."""
        near = np.flatnonzero(d < self.cfg.merge_m)
        if not len(near):
            return element, score
        raised = 1 - (1 - score) * (1 - self.cfg.confirm * memory[near].max())
        if self.cfg.fuse == 0:
            return element, raised
        weights = np.concatenate([[score], self.cfg.fuse * memory[near]])
        shapes = [points] + [aligned(points, remembered[r], element.closed) for r in near]
        mean = np.tensordot(weights / weights.sum(), np.stack(shapes), axes=1)
        return MapElement(element.cls, mean), raised


def aligned(reference: np.ndarray, other: np.ndarray, closed: bool) -> np.ndarray:
    """(P, 2) points, (P, 2) points of the same element from another frame, both resampled evenly
    along it -> ``other`` re-ordered point for point onto ``reference``: reversed if that lies
    closer and, for a closed ring, rotated to the best starting point as well."""
    n = len(other)
    starts = np.arange(n) if closed else np.zeros(1, dtype=int)
    index = (starts[:, None] + np.arange(n)[None, :]) % n  # (S, P): each starting point's order
    orders = np.concatenate([other[index], other[::-1][index]])  # (2 S, P, 2)
    errors = np.linalg.norm(orders - reference, axis=2).mean(axis=1)
    return orders[int(np.argmin(errors))]
