"""Where the sparse codec's loss comes from: the cells it keeps, and what dropping the others does.

The sparse codec sends only the RSU cells whose confidence (the message's last channel) clears
a threshold; the vehicle gets zeros for the features of the others and DROPPED_LOGIT for their
confidence. For a checkpoint on a split this prints and records, per threshold:
- the share of all RSU cells kept, of the relevance target's cells, and of each class's GT line
  cells (the targets the confidence and the RSU line head learn);
- the mAP with the message dense, sparsified, and with each half of sparsification alone: the
  dropped cells' features zeroed (confidence untouched), or their confidence set to
  DROPPED_LOGIT (features untouched).
The masks are the codec's own (shared.wire.codec.keep_mask) on the fp32 message, without the
int8 step, which costs nothing measurable (bench_codec).

    python -m benchmarks.bench_sparse --checkpoint checkpoints/tiny-vi.pt --data data/tiny [--limit 120]
    python -m benchmarks.bench_sparse --drive --record sparse-drive
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from benchmarks.common import record
from benchmarks.drive import make_drive
from shared.data.loader import V2IDataset
from shared.map_elements import CLASSES
from shared.metrics.chamfer_ap import FrameVectors, evaluate
from shared.model.inputs import collate
from shared.model.v2i_hd import V2IHD
from shared.training.checkpoint import load_model
from shared.training.data import MapDataset
from shared.training.evaluate import frame_vectors
from shared.training.train import forward_batch
from shared.wire.codec import DROPPED_LOGIT, keep_mask

THRESHOLDS = (0.2, 0.5)
VARIANTS = ("dense", "sparse", "features_zeroed", "confidence_dropped")


def dropped(message: torch.Tensor, threshold: float) -> torch.Tensor:
    """(B, C'+1, H, W) message -> (B, H, W) bool, the cells the sparse codec would not send."""
    return torch.from_numpy(np.stack([~keep_mask(m[-1].numpy(), threshold) for m in message]))


def link_for(variant: str, threshold: float) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """The RSU message as the vehicle gets it under ``variant`` (None: untouched)."""
    if variant == "dense":
        return None

    def link(message: torch.Tensor) -> torch.Tensor:
        out, gone = message.clone(), dropped(message, threshold)  # (B, C'+1, H, W), (B, H, W)
        if variant in ("sparse", "features_zeroed"):
            out[:, :-1] = out[:, :-1].masked_fill(gone[:, None], 0.0)
        if variant in ("sparse", "confidence_dropped"):
            out[:, -1] = out[:, -1].masked_fill(gone, DROPPED_LOGIT)
        return out

    return link


def keep_rates(model: V2IHD, batches: list[dict], threshold: float) -> dict:
    """Shares of all RSU cells, of the relevance target and of each class's GT line cells kept."""
    kept, relevant, per_class = [], [], {c.value: [] for c in CLASSES}
    for batch in batches:
        idx = batch["rsu_present"].nonzero()[:, 0]
        if len(idx) == 0:
            continue
        message = model.encode_rsu(
            *(batch[k][idx] for k in ("rsu_images", "rsu_intrinsics", "rsu_cam_from_grid", "rsu_mask"))
        )
        keep = ~dropped(message, threshold)
        for j, i in enumerate(idx.tolist()):
            target = batch["targets"][i]
            kept.append(float(keep[j].float().mean()))
            relevant.append(float(keep[j][target["rsu_relevance"] > 0].float().mean()))
            for c in CLASSES:
                on = target["rsu_lines"][c.index] > 0
                if bool(on.any()):
                    per_class[c.value].append(float(keep[j][on].float().mean()))
    return {
        "cells": share(kept),
        "relevance_cells": share(relevant),
        "line_cells": {k: share(v) for k, v in per_class.items()},
    }


def share(values: list[float]) -> float | None:
    return round(float(np.mean(values)), 3) if values else None


def score(model: V2IHD, batches: list[dict], gts: list[FrameVectors], link: Callable | None) -> dict:
    preds = []
    for batch in batches:
        preds += frame_vectors(model, forward_batch(model, batch, link), batch)
    m = evaluate(preds, gts)
    return {"mAP": round(m["mAP"], 2), "AP": {k: round(v["AP"], 2) for k, v in m["classes"].items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("checkpoints/tiny-vi.pt"))
    parser.add_argument("--data", type=Path, default=Path("data/tiny"))
    parser.add_argument("--limit", type=int, default=120, help="val samples")
    parser.add_argument("--drive", action="store_true", help="the system benchmark's drive, not --data")
    parser.add_argument("--record", default="sparse", help="results/<name>.json to write")
    args = parser.parse_args()
    model, _ = load_model(args.checkpoint)
    if not model.cfg.rsu_line_head:
        parser.error(f"{args.checkpoint}: needs a V&I checkpoint with the RSU line head (its targets)")
    with tempfile.TemporaryDirectory() as tmp, torch.no_grad():
        data, split, limit = args.data, "val", args.limit
        if args.drive:  # its frames are the first train samples
            data, split, limit = make_drive(Path(tmp) / "drive"), "train", 16
        ds = V2IDataset(data, split=split)
        view = Subset(MapDataset(ds, model.cfg, "vi", augment=False), range(min(limit, len(ds))))
        batches = list(
            DataLoader(view, batch_size=4, collate_fn=collate)
        )  # images read once, reused by every pass
        gts = [FrameVectors(ds[i].token, ds[i].gt) for i in view.indices]
        dense = score(model, batches, gts, None)  # the same at every threshold
        rows = []
        for t in THRESHOLDS:
            row = {"threshold": t, "kept": keep_rates(model, batches, t), "dense": dense}
            for variant in VARIANTS[1:]:
                row[variant] = score(model, batches, gts, link_for(variant, t))
            rows.append(row)
            maps = "  ".join(f"{v} {row[v]['mAP']:.2f}" for v in VARIANTS)
            print(f"threshold {t}: kept {row['kept']}\n  mAP: {maps}")
    path = record(
        args.record,
        {
            "checkpoint": str(args.checkpoint),
            "data": "the system benchmark's drive" if args.drive else str(args.data),
            "split": split,
            "samples": len(gts),
            "rows": rows,
        },
    )
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
