"""What runs after the network: the fitted heads a checkpoint carries and the profiles that use them.

``HeadsConfig`` says which heads were fitted after training (``v2i fit``) and their shapes;
``PipelineConfig`` is one profile: which stages run, in the order ``MapPipeline`` runs them, and
their settings. A checkpoint stores both beside the network's own config, so that either can
change alone.
"""

from __future__ import annotations

from typing import Literal, get_args

from pydantic import Field, model_validator

from shared.map_elements import MapClass
from shared.model.config import Strict
from shared.pipeline.map_memory import MapMemoryConfig

Scoring = Literal["class", "line_evidence", "rescorer"]
# the profiles a shipped checkpoint carries: the fast default and the opt-in full one
Profile = Literal["default", "full"]
PROFILE_NAMES: tuple[str, ...] = get_args(Profile)


class RescorerHead(Strict):
    """A learned pair scorer (shared/pipeline/rescorer.py)."""

    hidden: int = Field(64, ge=1, description="width of its two hidden layers")
    network_features: bool = Field(
        True, description="it also reads the last decoder layer's instance feature and the fused BEV"
    )
    line_power: float = Field(
        0.5, ge=0, description="the power of the line evidence in the base score its features hold"
    )


class StripRefinerHead(Strict):
    """Elements' points moved along their normals (shared/pipeline/strip_refiner.py)."""

    width: int = Field(24, ge=1, description="channels of its CNN")
    points: int = Field(20, ge=2, description="points along each element that it moves")
    reach_m: float = Field(1.6, gt=0, description="how far along the normal each strip looks, each way")
    step_m: float = Field(0.1, gt=0, description="ground spacing of the strip's samples")
    rsu_tile_m: float = Field(
        0.0, ge=0, description="cells of the RSU ground tile it also reads (0: the front image only)"
    )


class CrossingRefinerHead(Strict):
    """Crossings placed as rectangles (shared/pipeline/crossing_refiner.py); it reads the RSU
    ground tile the strip refiner reads, where that one does."""

    width: int = Field(24, ge=1, description="channels of its CNN")
    points: int = Field(16, ge=2, description="points along each edge where the images are read")
    reach_m: float = Field(3.0, gt=0, description="how far each edge may move, each way")
    step_m: float = Field(0.1, gt=0, description="ground spacing of the strip's samples")


class HeadsConfig(Strict):
    """The heads fitted after training, in the order ``v2i fit`` fits them (None: not fitted)."""

    rescorer: RescorerHead | None = None
    strip_refiner: StripRefinerHead | None = None
    crossing_refiner: CrossingRefinerHead | None = None
    placement_scorer: bool = Field(False, description="a per-class logistic model of the placed scores")

    @property
    def ring_points(self) -> int:
        """Points of a crossing the crossing refiner placed: as many as a line the strip refiner placed."""
        return self.strip_refiner.points if self.strip_refiner is not None else StripRefinerHead().points

    @property
    def tile_m(self) -> float:
        """Cells of the RSU ground tile the refiners read (0: none)."""
        return self.strip_refiner.rsu_tile_m if self.strip_refiner is not None else 0.0


class PipelineConfig(Strict):
    """One profile: the stages after ``decode_map`` in the order they run, and their settings."""

    scores: Scoring = Field(
        "rescorer",
        description="how each (instance, class) pair is scored: its class probability, times the BEV "
        "line evidence along it to line_power, or by the fitted rescorer",
    )
    line_power: float = Field(0.5, ge=0, description="scores line_evidence: the evidence's power")
    keep: int = Field(50, ge=1, description="pairs kept per frame, best first (MapTR keeps 50)")
    place_top_k: int = Field(0, ge=0, description="the refiners place the frame's best this many (0: all)")
    crossing_passes: int = Field(0, ge=0, description="crossing refiner passes (0: it does not run)")
    strip_passes: int = Field(0, ge=0, description="strip refiner passes (0: it does not run)")
    fill_unsure: tuple[MapClass, ...] = Field(
        (), description="classes whose points the strip refiner is not sure of follow the sure ones"
    )
    placement_scores: bool = Field(False, description="score the placed elements again (placement scorer)")
    memory: MapMemoryConfig | None = Field(None, description="carry the drive's earlier maps forward")

    @model_validator(mode="after")
    def _placement_needs_a_refiner(self) -> PipelineConfig:
        if self.placement_scores and self.crossing_passes == self.strip_passes == 0:
            raise ValueError("placement_scores reads how sure the refiners were: set a refiner's passes")
        if self.fill_unsure and self.strip_passes == 0:
            raise ValueError("fill_unsure is the strip refiner's: set strip_passes")
        return self

    @property
    def places(self) -> bool:
        """Whether a refiner runs."""
        return self.crossing_passes > 0 or self.strip_passes > 0


def require_heads(profile: PipelineConfig, heads: HeadsConfig, name: str = "profile") -> None:
    """ValueError naming the first stage of ``profile`` whose head ``heads`` lacks."""
    needs = [
        (profile.scores == "rescorer", heads.rescorer is not None, "scores: rescorer", "rescorer"),
        (profile.strip_passes > 0, heads.strip_refiner is not None, "strip_passes", "strip refiner"),
        (
            profile.crossing_passes > 0,
            heads.crossing_refiner is not None,
            "crossing_passes",
            "crossing refiner",
        ),
        (profile.placement_scores, heads.placement_scorer, "placement_scores", "placement scorer"),
    ]
    for wanted, fitted, field, head in needs:
        if wanted and not fitted:
            raise ValueError(
                f"{name}: {field} needs a fitted {head}, which this checkpoint has not (v2i fit)"
            )


def network_only(scores: Scoring = "line_evidence") -> PipelineConfig:
    """The profile of a network without fitted heads: its top pairs, scored by ``scores``."""
    return PipelineConfig(scores=scores)
