"""`v2i evaluate`: a checkpoint's pipeline over a dataset split: predictions, metrics and pictures."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from shared.checkpoint import load_pipeline, require_rsu_half
from shared.data.loader import V2IDataset
from shared.data.sample import Sample
from shared.data.viz import SHOW_SCORE, sample_figure, tile_figure
from shared.io import write_json_atomic
from shared.map_elements import MapElement, transform_elements
from shared.metrics.chamfer_ap import DEFAULT_THRESHOLDS, FrameVectors, evaluate
from shared.metrics.score import vector_json
from shared.model.config import Precision
from shared.model.inputs import collate, rsu_inputs, upsampling_note
from shared.pipeline.config import PipelineConfig
from shared.pipeline.ground_tile import batch_tiles, render_tile
from shared.pipeline.pipeline import DrivePosition, FrameInputs, MapPipeline
from shared.training.data import MapDataset, forward_batch, to_device
from shared.training.device import pick_device
from shared.wire import CodecSpec, decode_tensor, encode_tensor


def frames_json(frames: list[FrameVectors]) -> dict:
    """Frames in the ``v2i score`` file format (scores only for predictions)."""
    out = []
    for f in frames:
        scores = [None] * len(f.elements) if f.scores is None else f.scores
        vectors = [vector_json(e, s) for e, s in zip(f.elements, scores, strict=True)]
        out.append({"token": f.token, "vectors": vectors})
    return {"frames": out}


def batch_inputs(pipeline: MapPipeline, batch: dict, samples: dict[str, Sample]) -> FrameInputs:
    """What the pipeline's stages read of a collated batch: the RSU ground tiles its refiners
    read, rendered as each frame's RSU renders them, and where each frame lies in its drive
    (for the map memory)."""
    cells = pipeline.tile_grid
    tiles = batch_tiles(batch, cells) if cells is not None else None
    drives = None
    if pipeline.memory is not None:
        picked = [samples[t] for t in batch["tokens"]]
        drives = [DrivePosition(s.sequence, s.frame, s.ego_pose) for s in picked]
    return FrameInputs.of_batch(batch, tiles, drives)


def codec_link(codec: CodecSpec, seen: dict[str, list[float]]):
    """A ``forward_batch`` link that sends every RSU message through ``codec`` (encode -> bytes ->
    decode), as the deployed system does, and appends each message's size and encode and decode
    ms to ``seen["bytes"]``, ``seen["encode_ms"]`` and ``seen["decode_ms"]``."""

    def link(message: torch.Tensor) -> torch.Tensor:
        out = []
        for item in message.cpu().numpy():
            start = time.perf_counter()
            data, spec = encode_tensor(item, codec)
            encoded = time.perf_counter()
            out.append(decode_tensor(data, spec, item.shape))
            seen["encode_ms"].append((encoded - start) * 1e3)
            seen["decode_ms"].append((time.perf_counter() - encoded) * 1e3)
            seen["bytes"].append(len(data))
        return torch.from_numpy(np.stack(out)).to(message.device)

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
    profile: str | PipelineConfig = "default",
) -> dict:
    """mode "v": vehicle only; "vi": with the RSU. Runs the checkpoint's ``profile`` (a name, or
    a whole PipelineConfig) and writes predictions.json, gt.json, metrics.json and a few PNGs
    into out_dir; returns the metrics (with timing).

    codec: send every RSU message through this wire codec, as the deployed system does; the
    metrics then carry the measured bytes per message. precision: "fp32" or "bf16"
    (V2IHD.set_precision). Frames are run in capture order within each drive, as a vehicle
    meets them (the map memory of a profile that has one reads the drive's earlier frames).
    """
    dev = pick_device(device)
    pipeline, ckpt = load_pipeline(checkpoint, profile, dev, precision)
    if mode == "vi":
        require_rsu_half(ckpt, "be evaluated with the RSU")
    network = pipeline.network
    ds = V2IDataset(data_dir, split=split)
    view = MapDataset(ds, network.cfg, "v" if mode == "v" else "vi", augment=False)
    # the first sample with RSU cameras (if any) shows every camera kind the split holds
    first = next((s for s in ds if s.roadside), ds[0]) if len(ds) else None
    note = upsampling_note(first, network.cfg, rsu=mode != "v") if first is not None else None
    if note:
        print(note, file=sys.stderr)
    indices = list(range(len(view)))[:limit]
    loaded = [ds[i] for i in indices]
    samples = {s.token: s for s in loaded}
    order = sorted(indices, key=lambda i: (loaded[i].sequence, loaded[i].frame))
    loader = DataLoader(Subset(view, order), batch_size=4, collate_fn=collate)
    preds, compute_s = [], 0.0
    wire: dict[str, list[float]] = {"bytes": [], "encode_ms": [], "decode_ms": []}
    link = codec_link(codec, wire) if codec is not None else None
    with torch.no_grad():
        for batch in tqdm(loader, disable=not progress, desc=f"evaluate {mode}", unit="batch"):
            batch = to_device(batch, dev)
            inputs = batch_inputs(pipeline, batch, samples)  # the tiles are the RSU's work: not timed
            start = time.perf_counter()
            maps = pipeline.maps(forward_batch(network, batch, link), inputs)
            compute_s += time.perf_counter() - start
            for token, items in zip(batch["tokens"], maps, strict=True):
                preds.append(FrameVectors(token, [e for e, _ in items], np.array([s for _, s in items])))
    gts = [FrameVectors(s.token, s.gt) for s in loaded]
    metrics = evaluate(preds, gts, thresholds)
    metrics.update(
        {
            "mode": mode,
            "checkpoint": str(checkpoint),
            "profile": profile if isinstance(profile, str) else "given",
            "pipeline": pipeline.cfg.model_dump(mode="json"),
            "precision": precision,
            "compute_fps": round(len(indices) / max(compute_s, 1e-9), 2),
        }
    )
    if codec is not None and wire["bytes"]:
        metrics["codec"] = codec.model_dump(mode="json")
        metrics["payload_bytes_per_message"] = round(float(np.mean(wire["bytes"])), 1)
        metrics["codec_ms"] = {k: round(float(np.median(wire[k])), 2) for k in ("encode_ms", "decode_ms")}
    out_dir.mkdir(parents=True, exist_ok=True)
    by_token = {p.token: p for p in preds}
    write_json_atomic(out_dir / "predictions.json", frames_json([by_token[g.token] for g in gts]))
    write_json_atomic(out_dir / "gt.json", frames_json(gts))
    write_json_atomic(out_dir / "metrics.json", metrics, indent=2)
    for sample in loaded[:: max(1, len(loaded) // max(pictures, 1))][:pictures]:
        write_pictures(pipeline, ds, sample, by_token[sample.token], mode, out_dir)
    return metrics


def write_pictures(
    pipeline: MapPipeline, ds: V2IDataset, sample: Sample, pred: FrameVectors, mode: str, out_dir: Path
) -> None:
    """The sample's cameras and BEV with its GT and the predictions scoring SHOW_SCORE or more;
    in V&I mode with refiners that read the RSU's ground tile, that tile with both over it too."""
    shown = [e for e, s in zip(pred.elements, pred.scores, strict=True) if s >= SHOW_SCORE]
    images = [ds.load_image(r.view) for r in sample.roadside]
    figure = sample_figure(sample, ds.load_image(sample.front), images, predictions=shown)
    cv2.imwrite(str(out_dir / f"{sample.token}_{mode}.png"), figure)
    if mode == "vi" and pipeline.tile_grid is not None and sample.rsu_grids:
        cv2.imwrite(
            str(out_dir / f"{sample.token}_{mode}_tile.png"), tile_picture(pipeline, sample, images, shown)
        )


def tile_picture(
    pipeline: MapPipeline, sample: Sample, images: list[np.ndarray], shown: list[MapElement]
) -> np.ndarray:
    """The ground tile the sample's RSU sends, with its GT and the shown predictions over it."""
    world_from_grid = sample.rsu_grids[0].world_from_grid
    x = rsu_inputs([r.view for r in sample.roadside], images, world_from_grid, pipeline.network.cfg)
    grid = pipeline.tile_grid
    tile = render_tile(x["rsu_images"], x["rsu_intrinsics"], x["rsu_cam_from_grid"], x["rsu_mask"], grid)
    grid_from_ego = world_from_grid.inverse() @ sample.ego_pose
    in_grid = [transform_elements(e, grid_from_ego) for e in (sample.gt, shown)]
    return tile_figure(tile.numpy(), grid, *in_grid)
