"""`v2i fit`: the heads fitted after training, in the one order that makes each fit sound.

    rescorer -> strip refiner -> crossing refiner -> placement scorer

Each head is fitted to what the pipeline before it gives on datasets the network never trained
on, as the vehicle runs it: a V&I network with the RSU and with the link down (``modes_for``), a
vehicle-only one without an RSU. The refiners learn from the elements the scores keep; the
placement scorer from the placements of the profile it serves. So fitting a head again means
fitting every head after it again: ``fit_heads`` starts at a head (``--from``), keeps the ones
before it and fits the rest. Only heads learn; the network's weights are copied unchanged.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import torch
from pydantic import Field, model_validator
from torch import nn
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from shared.checkpoint import (
    Checkpoint,
    CheckpointError,
    checkpoint_of,
    load_heads,
    load_network,
    read_payload,
    write_checkpoint,
)
from shared.data.loader import V2IDataset
from shared.geometry import BevGrid
from shared.map_elements import MapClass, MapElement
from shared.model.config import Precision, Strict
from shared.model.inputs import collate
from shared.model.v2i_hd import V2IHD
from shared.pipeline.config import (
    CrossingRefinerHead,
    HeadsConfig,
    PipelineConfig,
    RescorerHead,
    StripRefinerHead,
    network_only,
    require_heads,
)
from shared.pipeline.ground_tile import TileView, batch_tiles, tile_grid
from shared.pipeline.map_memory import MapMemoryConfig
from shared.pipeline.pipeline import Camera, FrameInputs, Heads, MapPipeline, ScoredMap
from shared.training.data import MapDataset, forward_batch, to_device
from shared.training.device import pick_device

HEADS: tuple[str, ...] = ("rescorer", "strip_refiner", "crossing_refiner", "placement_scorer")


class RescorerFit(Strict):
    head: RescorerHead = RescorerHead()
    steps: int = Field(3000, ge=1, description="AdamW steps of 8192 pairs")
    every: int = Field(2, ge=1, description="fit on every N-th train sample")


class StripRefinerFit(Strict):
    head: StripRefinerHead = StripRefinerHead()
    steps: int = Field(2000, ge=1, description="AdamW steps of 128 elements")
    every: int = Field(2, ge=1, description="fit on every N-th train sample")
    match_m: float = Field(
        1.5, gt=0, description="chamfer within which a prediction is the GT element it becomes"
    )


class CrossingRefinerFit(Strict):
    head: CrossingRefinerHead = CrossingRefinerHead()
    steps: int = Field(2000, ge=1, description="AdamW steps of 128 edges")
    every: int = Field(2, ge=1, description="fit on every N-th train sample")
    # the decoder's crossings lie further from their GT than its lines (about 1 m off-centre and
    # 1.4 times as deep on the tiny files), so the net for examples is wider than the strip refiner's
    match_m: float = Field(2.5, gt=0, description="chamfer within which a crossing is the GT one it becomes")


class PlacementScorerFit(Strict):
    profile: str = Field("full", description="the profile whose placements the scorer is fitted on")
    steps: int = Field(200, ge=1, description="L-BFGS iterations per class, at most")
    every: int = Field(4, ge=1, description="fit on every N-th train sample")


# The profiles a fitted file runs unless its fit settings say otherwise, chosen from the stage
# ablation (benchmarks/bench_pipeline.py): the default places only each frame's best elements
# and reads the images once for lines, so that a V&I frame keeps 10 FPS on 2 CPU threads; the
# full one runs every stage on every kept element, the map memory included.
STANDARD_PROFILES: dict[str, PipelineConfig] = {
    "default": PipelineConfig(
        place_top_k=12,
        crossing_passes=2,
        strip_passes=1,
        fill_unsure=(MapClass.DIVIDER,),
        placement_scores=True,
    ),
    "full": PipelineConfig(
        crossing_passes=2,
        strip_passes=2,
        fill_unsure=(MapClass.DIVIDER,),
        placement_scores=True,
        memory=MapMemoryConfig(),
    ),
}


class FitConfig(Strict):
    """How ``v2i fit`` fits each head, and the profiles the fitted file runs (``default`` and,
    opt-in, ``full``)."""

    precision: Precision = Field("fp32", description="the network's forward passes while fitting")
    rescorer: RescorerFit = RescorerFit()
    strip_refiner: StripRefinerFit = StripRefinerFit()
    crossing_refiner: CrossingRefinerFit = CrossingRefinerFit()
    placement_scorer: PlacementScorerFit = PlacementScorerFit()
    profiles: dict[str, PipelineConfig] = Field(default_factory=lambda: dict(STANDARD_PROFILES))

    @model_validator(mode="after")
    def _profiles(self) -> FitConfig:
        if "default" not in self.profiles:
            raise ValueError("profiles: a 'default' profile is required")
        if self.placement_scorer.profile not in self.profiles:
            raise ValueError(
                f"placement_scorer.profile: '{self.placement_scorer.profile}' is not in profiles"
            )
        return self


def modes_for(ckpt: Checkpoint) -> list[str]:
    """The inputs a network meets in service: a V&I network also runs with the link down (the
    vehicle decodes alone when no RSU frame arrives in time), so its heads learn both; a
    vehicle-only network never had an RSU and is fitted without one."""
    return ["v"] if ckpt.trained_mode == "v" else ["vi", "v"]


def service_batches(
    network: V2IHD,
    datasets: list[V2IDataset],
    stride: int,
    modes: list[str],
    device: torch.device,
    task: str,
    progress: bool,
) -> Iterator[tuple[dict, dict[str, list[MapElement]]]]:
    """Every ``stride``-th train sample of each dataset, in each mode, as batches of 4 on
    ``device``, each with its dataset's GT by token; ``task`` names the progress bar."""
    for ds in datasets:
        indices = list(range(0, len(ds), stride))
        gts = {s.token: s.gt for s in (ds[i] for i in indices)}
        for mode in modes:
            view = Subset(MapDataset(ds, network.cfg, mode, augment=False), indices)
            loader = DataLoader(view, batch_size=4, collate_fn=collate)
            for batch in tqdm(loader, disable=not progress, desc=f"{task} {ds.root.name} {mode}"):
                yield to_device(batch, device), gts


@dataclass
class ServiceFrame:
    """One fitting frame as the pipeline before a head leaves it: its kept pairs (the best
    ``place_top_k`` placed where the profile places), their (placed, 2) cues, its GT, its front
    camera and the RSU ground tile the head reads (None: none)."""

    items: ScoredMap
    cues: torch.Tensor
    gt: list[MapElement]
    camera: Camera
    tile: TileView | None


def service_frames(
    pipeline: MapPipeline,
    datasets: list[V2IDataset],
    stride: int,
    modes: list[str],
    task: str,
    progress: bool = True,
    tile_cells: BevGrid | None = None,
) -> Iterator[ServiceFrame]:
    """Every ``stride``-th train sample of each dataset, in each mode, through ``pipeline`` up to
    its refiners; ``tile_cells``: the ground tile's grid where the fitted head reads one."""
    device = next(pipeline.network.parameters()).device
    for batch, gts in service_batches(pipeline.network, datasets, stride, modes, device, task, progress):
        tiles = batch_tiles(batch, tile_cells) if tile_cells is not None else None
        inputs = FrameInputs.of_batch(batch, tiles)
        with torch.no_grad():
            placed = pipeline.placed_maps(forward_batch(pipeline.network, batch), inputs)
        for i, (token, (items, cues)) in enumerate(zip(batch["tokens"], placed, strict=True)):
            yield ServiceFrame(items, cues, gts[token], inputs.camera(i), inputs.tiles[i])


@dataclass
class FitContext:
    """What every head's fitter reads: the network, the heads fitted before it, the datasets,
    the modes, the fit settings and whether to show progress."""

    ckpt: Checkpoint
    network: V2IHD
    heads: Heads
    datasets: list[V2IDataset]
    modes: list[str]
    cfg: FitConfig
    progress: bool

    def pipeline(self, profile: PipelineConfig | None = None) -> MapPipeline:
        """The network and the heads fitted so far, as ``profile`` runs them (None: their kept
        pairs, scored by the rescorer where one is fitted)."""
        scores = "rescorer" if self.heads.rescorer is not None else "line_evidence"
        return MapPipeline(self.network, self.heads, profile or network_only(scores))

    def tile_cells(self, tile_m: float) -> BevGrid | None:
        """The ground tile's cells at ``tile_m`` metres (None for 0), for a head being fitted."""
        return tile_grid(self.network.cfg.rsu_bev.to_grid(), tile_m) if tile_m > 0 else None


# each head's fitter: the context -> (the fitted module, its settings in HeadsConfig, its record)
Fitter = Callable[[FitContext], tuple[nn.Module, object, dict]]


def fitters() -> dict[str, Fitter]:
    """Each head's fitter, by name (imported here: each module imports this one)."""
    from shared.training.fit_crossing_refiner import fit_crossing_refiner
    from shared.training.fit_placement_scorer import fit_placement_scorer
    from shared.training.fit_rescorer import fit_rescorer
    from shared.training.fit_strip_refiner import fit_strip_refiner

    return {
        "rescorer": fit_rescorer,
        "strip_refiner": fit_strip_refiner,
        "crossing_refiner": fit_crossing_refiner,
        "placement_scorer": fit_placement_scorer,
    }


def runnable_profiles(
    profiles: dict[str, PipelineConfig], heads: HeadsConfig, say: bool = True
) -> dict[str, PipelineConfig]:
    """The profiles the fitted heads can run. A file fitted part of the way (``--to``) carries
    those only; the rest are named, with the head they wait for. None at all: the file runs its
    kept pairs with its scores (``Checkpoint.profile``)."""
    out = {}
    for name, profile in profiles.items():
        try:
            require_heads(profile, heads, f"profile {name}")
        except ValueError as exc:
            if say:
                print(f"not written: {exc}", flush=True)
            continue
        out[name] = profile
    return out


def fit_heads(
    checkpoint: Path,
    data_dirs: list[Path],
    out: Path,
    cfg: FitConfig,
    start: str = HEADS[0],
    stop: str = HEADS[-1],
    command: str = "",
    device: str | None = None,
    progress: bool = True,
) -> dict[str, dict]:
    """Fit ``checkpoint``'s heads from ``start`` to ``stop``, in order, on ``data_dirs``' train
    splits and write the network with its heads and ``cfg.profiles`` to ``out`` (atomically). The
    heads before ``start`` are kept and must be there; those after ``stop`` are not fitted (the
    profiles that need them are not written). Returns each fitted head's record."""
    for option, head in (("--from", start), ("--to", stop)):
        if head not in HEADS:
            raise ValueError(f"{option}: '{head}', expected one of {', '.join(HEADS)}")
    if HEADS.index(stop) < HEADS.index(start):
        raise ValueError(f"--to {stop} comes before --from {start} (the order is {' -> '.join(HEADS)})")
    payload = read_payload(checkpoint)
    if "optimizer" in payload and Path(out).resolve() == Path(checkpoint).resolve():
        raise ValueError(
            f"{checkpoint} is a training checkpoint (resumable state): write the fitted file elsewhere"
        )
    ckpt = checkpoint_of(checkpoint, payload)
    before = HEADS[: HEADS.index(start)]
    missing = [h for h in before if not getattr(ckpt.heads, h)]
    if missing:
        raise CheckpointError(
            f"{checkpoint}: has no {missing[0]} (fit it first: v2i fit --from {missing[0]})"
        )
    datasets = [V2IDataset(d, split="train") for d in data_dirs]
    kept = {h: getattr(ckpt.heads, h) for h in before}
    ckpt.heads = HeadsConfig(**kept)
    ckpt.head_weights = {k: v for k, v in ckpt.head_weights.items() if k.split(".")[0] in before}
    dev = pick_device(device)
    network = load_network(ckpt, dev)
    network.set_precision(cfg.precision)
    heads = load_heads(ckpt, dev)
    context = FitContext(ckpt, network, heads, datasets, modes_for(ckpt), cfg, progress)
    records: dict[str, dict] = {}
    for head in HEADS[HEADS.index(start) : HEADS.index(stop) + 1]:
        module, settings, record = fitters()[head](context)
        ckpt.heads = ckpt.heads.model_copy(update={head: settings})
        heads = Heads(ckpt.heads, ckpt.network)
        heads.load_state_dict(
            {**context.heads.state_dict(), **{f"{head}.{k}": v for k, v in module.state_dict().items()}}
        )
        context.heads = heads.to(dev).eval()
        records[head] = {
            **record,
            "data": [str(d) for d in data_dirs],
            "modes": context.modes,
            "command": command,
        }
    ckpt.head_weights = {k: v.cpu() for k, v in context.heads.state_dict().items()}
    ckpt.profiles = runnable_profiles(cfg.profiles, ckpt.heads, progress)
    kept_records = {h: r for h, r in ckpt.meta.get("fit", {}).items() if h in before}
    ckpt.meta = {**ckpt.meta, "fit": {**kept_records, **records}}
    write_checkpoint(ckpt, out)
    return records
