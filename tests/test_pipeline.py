"""MapPipeline: the one place the stages after the network are put together, and each stage's contract."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from shared.geometry import Pose
from shared.map_elements import MapClass, MapElement
from shared.model.config import network_preset
from shared.model.v2i_hd import build_network
from shared.pipeline.config import (
    CrossingRefinerHead,
    HeadsConfig,
    PipelineConfig,
    RescorerHead,
    StripRefinerHead,
    require_heads,
)
from shared.pipeline.map_memory import MapMemoryConfig
from shared.pipeline.pipeline import DrivePosition, FrameInputs, Heads, MapPipeline
from tests.test_refiner import CAM_FROM_EGO, INTRINSICS
from tests.test_training import TINY_NETWORK

HEADS = HeadsConfig(
    rescorer=RescorerHead(hidden=8),
    strip_refiner=StripRefinerHead(width=4, points=8),
    crossing_refiner=CrossingRefinerHead(width=4, points=6),
    placement_scorer=True,
)


def pipeline(cfg: PipelineConfig) -> MapPipeline:
    torch.manual_seed(0)
    network = build_network(network_preset("tiny", TINY_NETWORK)).eval()
    heads = Heads(HEADS, network.cfg).eval()
    with torch.no_grad():  # peaked strips: every seen point moves
        heads.strip_refiner.head.weight.mul_(300.0)
        heads.crossing_refiner.head.weight.mul_(300.0)
    return MapPipeline(network, heads, cfg)


def inputs(frame: int = 0, drive: str = "d0", x: float = 0.0) -> FrameInputs:
    image = torch.rand(1, 3, 64, 128, generator=torch.Generator().manual_seed(frame))
    where = [DrivePosition(drive, frame, Pose.from_xyz_ypr(x, 0.0, 0.0, 0.0))]
    return FrameInputs(torch.tensor([False]), image, INTRINSICS[None], CAM_FROM_EGO[None], [None], where)


def items() -> list[tuple[MapElement, float]]:
    lines = [MapElement(MapClass.DIVIDER, np.array([[5.0, y], [15.0, y]])) for y in (1.0, -1.0, 3.0)]
    ring = np.array([[8.0, -3.0], [11.0, -3.0], [11.0, 3.0], [8.0, 3.0]])
    return [(lines[0], 0.9), (MapElement(MapClass.PED_CROSSING, ring), 0.8), (lines[1], 0.5), (lines[2], 0.1)]


def test_only_the_best_k_are_placed_and_each_by_its_refiner() -> None:
    given = items()
    placed, cues = pipeline(PipelineConfig(place_top_k=2, strip_passes=1, crossing_passes=1)).placed(
        given, (inputs().front[0], INTRINSICS, CAM_FROM_EGO), None
    )
    assert cues.shape == (2, 2) and [s for _, s in placed] == [s for _, s in given]  # scores kept
    assert len(placed[0][0].points) == 8 and not np.allclose(placed[0][0].points[[0, -1]], given[0][0].points)
    ring = placed[1][0].points  # the crossing: its rectangle, with as many points as a placed line
    assert len(ring) == 8 and set(np.round(ring[:, 0], 6)) != set(np.round(given[1][0].points[:, 0], 6))
    assert placed[2:] == given[2:]  # past the best k: as decoded
    # without crossing passes the strip refiner places a crossing's ring as it places a line
    strips_only = pipeline(PipelineConfig(strip_passes=1)).placed(
        given, (inputs().front[0], INTRINSICS, CAM_FROM_EGO), None
    )[0]
    assert len(strips_only[1][0].points) == 8 and all(len(e.points) == 8 for e, _ in strips_only)


def test_scores_after_placement_rank_the_frame_again() -> None:
    p = pipeline(PipelineConfig(scores="class", strip_passes=1, placement_scores=True))
    with torch.no_grad():  # the score's logit, less 5 m per metre of spread
        p.heads.placement_scorer.weight[:, 0] = 1.0
        p.heads.placement_scorer.weight[:, 2] = -5.0
    outputs = p.network(inputs().front, inputs().front_intrinsics, inputs().cam_from_ego)
    ((placed, cues),) = p.placed_maps(outputs, inputs())
    (ranked,) = p.maps(outputs, inputs())
    scores = [s for _, s in ranked]
    assert scores == sorted(scores, reverse=True) and len(ranked) == len(placed) == 4 * 3  # every pair
    assert sorted(scores) != sorted(s for _, s in placed)  # scored again, not only reordered


def test_the_memory_carries_a_drive_and_starts_afresh_on_the_next() -> None:
    p = pipeline(PipelineConfig(scores="class", memory=MapMemoryConfig(decay=0.5, min_score=0.0)))
    stop = MapElement(MapClass.STOP_LINE, np.array([[8.0, -1.0], [8.0, 1.0]]))
    assert p.remembered([(stop, 0.9)], inputs(0).drives[0]) == [(stop, 0.9)]
    ((carried, score),) = p.remembered([], inputs(1, x=2.0).drives[0])  # 2 m further on
    np.testing.assert_allclose(carried.points, [[6.0, -1.0], [6.0, 1.0]], atol=1e-9)
    assert score == pytest.approx(0.45)
    assert p.remembered([], inputs(0, drive="d1").drives[0]) == []  # another drive: nothing carried


def test_a_profile_names_the_head_it_lacks() -> None:
    with pytest.raises(ValueError, match="profile: crossing_passes needs a fitted crossing refiner"):
        require_heads(PipelineConfig(crossing_passes=1), HEADS.model_copy(update={"crossing_refiner": None}))
    with pytest.raises(ValueError, match="fill_unsure is the strip refiner's"):
        PipelineConfig(fill_unsure=(MapClass.DIVIDER,))
    network = build_network(network_preset("tiny", TINY_NETWORK))
    with pytest.raises(ValueError, match="scores: rescorer needs a fitted rescorer"):
        MapPipeline(network, Heads(HeadsConfig(), network.cfg), PipelineConfig())


def test_the_runtime_never_imports_training_code() -> None:
    code = (
        "import sys; import vehicle_client.service, roadside_unit.service, shared.services, shared.node, "
        "shared.checkpoint; print(sorted(m for m in sys.modules if m.startswith('shared.training')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
