"""`v2i evaluate`: run a checkpoint over a dataset split, write predictions, metrics and pictures."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from shared.data.loader import V2IDataset
from shared.data.sample import Sample
from shared.io import write_json_atomic
from shared.map_elements import MapElement, transform_elements
from shared.map_memory import MapMemoryConfig, with_memory
from shared.metrics.chamfer_ap import DEFAULT_THRESHOLDS, FrameVectors, evaluate
from shared.metrics.score import vector_json
from shared.model.config import Precision
from shared.model.ground_tile import render_tile
from shared.model.inputs import collate, rsu_inputs, upsampling_note
from shared.model.v2i_hd import V2IHD
from shared.rsu_average import RsuAverage
from shared.training.checkpoint import load_model, require_rsu_half
from shared.training.data import MapDataset
from shared.training.device import pick_device
from shared.training.train import forward_batch, to_device
from shared.viz import SHOW_SCORE, sample_figure, tile_figure
from shared.wire import CodecSpec, decode_tensor, encode_tensor


def frames_json(frames: list[FrameVectors]) -> dict:
    """Frames in the ``v2i score`` file format (scores only for predictions)."""
    out = []
    for f in frames:
        scores = [None] * len(f.elements) if f.scores is None else f.scores
        vectors = [vector_json(e, s) for e, s in zip(f.elements, scores, strict=True)]
        out.append({"token": f.token, "vectors": vectors})
    return {"frames": out}


def frame_vectors(
    model: V2IHD,
    outputs: list[dict],
    batch: dict,
    seg_power: float | None = None,
    refine: bool = True,
    refine_top_k: int | None = None,
) -> list[FrameVectors]:
    """One batch's network outputs (every decoder layer) -> one scored vector map per token, as
    ``v2i evaluate`` writes and scores them (``V2IHD.vector_maps``), placed by the network's
    fitted refiner unless ``refine`` is False (``V2IHD.refined``, its best ``refine_top_k``)."""
    items = model.vector_maps(outputs, batch["rsu_present"], seg_power)
    if refine:
        camera = batch["front"], batch["front_intrinsics"], batch["cam_from_ego"]
        items = model.refined(items, *camera, top_k=refine_top_k, tiles=model.ground_tiles(batch))
    tokens = batch["tokens"]
    return [
        FrameVectors(token, [e for e, _ in frame], np.array([s for _, s in frame]))
        for token, frame in zip(tokens, items, strict=True)
    ]


def check_capture_order(data_dir: Path, drives: list[tuple[str, int]]) -> None:
    """Raise ValueError unless each drive's frames come together and in capture order, as the
    RSU averaging (which keeps one drive's history at a time) reads them."""
    done: set[str] = set()
    for (drive, frame), (before, last) in zip(drives[1:], drives[:-1], strict=True):
        if drive != before:
            done.add(before)
            if drive in done:
                raise ValueError(
                    f"{data_dir}: drive {drive} is split; --rsu-average needs each drive's frames together"
                )
        elif frame <= last:
            raise ValueError(
                f"{data_dir}: drive {drive} frame {frame} after {last}; --rsu-average needs capture order"
            )


def averaged_link(
    average: RsuAverage,
    drives: list[tuple[str, int]],
    present: torch.Tensor,
    then: Callable[[torch.Tensor], torch.Tensor] | None,
) -> Callable[[torch.Tensor], torch.Tensor]:
    """A ``forward_batch`` link that averages each RSU message with the drive's earlier ones
    (``RsuAverage``), then hands them to ``then`` (the codec) where given. drives: each batch
    item's (drive, frame); present (B,) bool: the items whose messages the link receives."""
    sending = [d for d, p in zip(drives, present.tolist(), strict=True) if p]

    def link(message: torch.Tensor) -> torch.Tensor:  # (Bp, C' + 1, Hr, Wr)
        out = torch.stack([average(d, f, m) for (d, f), m in zip(sending, message, strict=True)])
        return out if then is None else then(out)

    return link


def run_evaluation(
    checkpoint: Path,
    data_dir: Path,
    mode: str,
    out_dir: Path,
    split: str = "val",
    thresholds: tuple[float, ...] = DEFAULT_THRESHOLDS,
    pictures: int = 4,
    device: str | None = None,
    limit: int | None = None,
    progress: bool = True,
    codec: CodecSpec | None = None,
    precision: Precision = "fp32",
    seg_rescore: float | None = None,
    memory: MapMemoryConfig | None = None,
    rsu_average: int = 1,
    refine: bool = True,
    refine_top_k: int | None = None,
    placement: dict | None = None,
) -> dict:
    """mode "v": vehicle only; "vi": with the RSU. Writes predictions.json, gt.json, metrics.json
    and a few PNGs into out_dir; returns the metrics (with timing).

    codec: send every RSU message through this wire codec (encode -> bytes -> decode), as the
    deployed system does; the metrics then carry the measured bytes per message.
    precision: "fp32" or "bf16" (V2IHD.set_precision).
    seg_rescore: score by the class probability times the BEV line evidence to this power
    (shared.model.predict); None: as the checkpoint scores, by its fitted rescorer if it has one
    (shared.model.rescorer), else with its ``decoder.seg_rescore``.
    memory: carry each drive's earlier predictions forward (shared.map_memory); None: single frames.
    rsu_average: the RSU sends the mean of its last this many messages of the drive
    (shared.rsu_average), before the codec, as ``v2i rsu --average-frames`` does; 1: each frame's own.
    refine: place the elements with the checkpoint's fitted refiners if it has them
    (shared.model.refiner, shared.model.crossing_refiner); False: as the decoder placed them.
    refine_top_k: refine each frame's best this many elements (0: all); None: the checkpoint's
    ``refiner.top_k``.
    placement: ``V2IHD.set_placement``'s settings of the refiners' passes and ``fill_unsure``
    (None, or a setting left out: the checkpoint's).
    """
    if rsu_average < 1:
        raise ValueError(f"rsu_average must be >= 1, got {rsu_average}")
    dev = pick_device(device)
    model, meta = load_model(checkpoint, dev)
    model.set_precision(precision)
    model.set_placement(**(placement or {}))
    cfg = model.cfg
    if mode == "vi":
        require_rsu_half(cfg, checkpoint, "be evaluated with the RSU")
    seg_power = cfg.decoder.seg_rescore if seg_rescore is None else seg_rescore
    if seg_power < 0:
        raise ValueError(f"seg_rescore must be >= 0, got {seg_power}")
    ds = V2IDataset(data_dir, split=split)
    view = MapDataset(ds, cfg, "v" if mode == "v" else "vi", augment=False)
    # the first sample with RSU cameras (if any) shows every camera kind the split holds
    first = next((s for s in ds if s.roadside), ds[0]) if len(ds) else None
    note = upsampling_note(first, cfg, rsu=mode != "v") if first is not None else None
    if note:
        print(note, file=sys.stderr)
    indices = list(range(len(view)))[:limit]
    samples = [ds[i] for i in indices]
    drive_of = {s.token: (s.sequence, s.frame) for s in samples}
    average = None
    if rsu_average > 1 and mode == "vi":
        check_capture_order(data_dir, [drive_of[s.token] for s in samples])
        average = RsuAverage(rsu_average)
    loader = DataLoader(torch.utils.data.Subset(view, indices), batch_size=4, collate_fn=collate)
    preds, compute_s = [], 0.0
    wire_bytes: list[int] = []

    def through_codec(message: torch.Tensor) -> torch.Tensor:
        out = []
        for item in message.cpu().numpy():
            data, spec = encode_tensor(item, codec)
            wire_bytes.append(len(data))
            out.append(decode_tensor(data, spec, item.shape))
        return torch.from_numpy(np.stack(out)).to(message.device)

    with torch.no_grad():
        for batch in tqdm(loader, disable=not progress, desc=f"evaluate {mode}", unit="batch"):
            batch = to_device(batch, dev)
            start = time.perf_counter()
            link = through_codec if codec is not None else None
            if average is not None:
                drives = [drive_of[t] for t in batch["tokens"]]
                link = averaged_link(average, drives, batch["rsu_present"], link)
            outputs = forward_batch(model, batch, link)
            frames = frame_vectors(model, outputs, batch, seg_rescore, refine, refine_top_k)
            compute_s += time.perf_counter() - start
            preds += frames
    gts = [FrameVectors(sample.token, sample.gt) for sample in samples]
    if memory is not None:
        drives = [(s.sequence, s.frame, s.ego_pose) for s in samples]
        start = time.perf_counter()
        preds = with_memory(preds, drives, memory, model.ego_grid)
        compute_s += time.perf_counter() - start  # the vehicle runs it too
    metrics = evaluate(preds, gts, thresholds)
    metrics["mode"] = mode
    metrics["checkpoint"] = str(checkpoint)
    metrics["precision"] = precision
    metrics["scores"] = model.scoring(seg_rescore)
    metrics["seg_rescore"] = None if metrics["scores"] == "rescorer" else seg_power
    metrics["refined"] = refine and (model.refiner is not None or model.crossings is not None)
    metrics["crossings_refined"] = refine and model.crossings is not None
    metrics["placement_rescored"] = refine and model.placement_scorer is not None
    if metrics["refined"]:
        metrics["refine_top_k"] = cfg.refiner.top_k if refine_top_k is None else refine_top_k
        metrics["refine_passes"] = {"strips": cfg.refiner.passes, "crossings": cfg.crossings.passes}
        metrics["fill_unsure"] = [c.value for c in cfg.refiner.fill_unsure]
    if memory is not None:
        metrics["memory"] = memory.model_dump(mode="json")
    metrics["rsu_average"] = rsu_average if average is not None else 1  # what the RSU messages had
    metrics["compute_fps"] = round(len(indices) / max(compute_s, 1e-9), 2)
    if codec is not None:
        metrics["codec"] = codec.model_dump(mode="json")
        metrics["payload_bytes_per_message"] = round(float(np.mean(wire_bytes)), 1) if wire_bytes else 0.0
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out_dir / "predictions.json", frames_json(preds))
    write_json_atomic(out_dir / "gt.json", frames_json(gts))
    write_json_atomic(out_dir / "metrics.json", metrics, indent=2)
    for i in indices[:: max(1, len(indices) // max(pictures, 1))][:pictures]:
        sample = ds[i]
        shown = [e for e, s in zip(preds[i].elements, preds[i].scores, strict=True) if s >= SHOW_SCORE]
        images = [ds.load_image(r.view) for r in sample.roadside]
        figure = sample_figure(sample, ds.load_image(sample.front), images, predictions=shown)
        cv2.imwrite(str(out_dir / f"{sample.token}_{mode}.png"), figure)
        if mode == "vi" and model.reads_tiles and sample.rsu_grids:
            picture = tile_picture(model, sample, images, shown)
            cv2.imwrite(str(out_dir / f"{sample.token}_{mode}_tile.png"), picture)
    return metrics


def tile_picture(
    model: V2IHD, sample: Sample, images: list[np.ndarray], shown: list[MapElement]
) -> np.ndarray:
    """The ground tile the sample's RSU sends, with its GT and the shown predictions over it."""
    world_from_grid = sample.rsu_grids[0].world_from_grid
    x = rsu_inputs([r.view for r in sample.roadside], images, world_from_grid, model.cfg)
    grid = model.tile_grid()
    tile = render_tile(x["rsu_images"], x["rsu_intrinsics"], x["rsu_cam_from_grid"], x["rsu_mask"], grid)
    grid_from_ego = world_from_grid.inverse() @ sample.ego_pose
    in_grid = [transform_elements(e, grid_from_ego) for e in (sample.gt, shown)]
    return tile_figure(tile.numpy(), grid, *in_grid)
