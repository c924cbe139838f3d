"""Does each BEV know where the lines are? The line-mask heads, against a constant and by blur.

Two heads read the BEV features the decoder is given or built from: the fused BEV's line head
(``bev_seg``, on the ego grid) and, for a model with one, the RSU line head on the RSU's own BEV
over its whole grid (``rsu_lines``, the message before any link). For a checkpoint on a val
split, per class: the head's BCE against the best constant (the class's positive rate, same
pos_weight); the mean probability on GT line cells, on cells near a line (1 to 3 cells away:
a blurred head puts its mass there) and elsewhere; and the IoU of the cells above 0.5 with the
line cells. A head no better than the constant means the features do not localize the
markings, whatever the decoder makes of them; a high "near" probability means they do, only
not to the cell.

    python -m benchmarks.bench_bev_seg --checkpoint checkpoints/tiny-vi.pt --data data/tiny [--mode vi]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import DataLoader, Subset

from benchmarks.common import record
from shared.data.loader import V2IDataset
from shared.map_elements import CLASSES
from shared.model.inputs import collate
from shared.training.checkpoint import load_model
from shared.training.data import MapDataset
from shared.training.train import forward_batch

NEAR_CELLS = 3  # "near a line": within this many cells of one (Chebyshev), but not on it


def bce(logits: Tensor, target: Tensor, pos_weight: float) -> float:
    return float(F.binary_cross_entropy_with_logits(logits, target, pos_weight=torch.tensor(pos_weight)))


def dilate(mask: Tensor, cells: int) -> Tensor:
    """(S, H, W) bool -> the cells within ``cells`` of a true one (a square neighbourhood)."""
    return F.max_pool2d(mask[:, None].float(), 2 * cells + 1, stride=1, padding=cells)[:, 0] > 0


def mean_where(prob: Tensor, where: Tensor) -> float | None:
    return round(float(prob[where].mean()), 3) if bool(where.any()) else None


def class_rows(logits: Tensor, masks: Tensor, pos_weight: float) -> dict[str, dict]:
    """logits, masks (S, K, H, W) -> per class: positive rate, BCE and the constant's, the mean
    probability on / near / off the lines, and IoU at 0.5."""
    rows = {}
    for cls in CLASSES:
        zk, mk = logits[:, cls.index], masks[:, cls.index]
        rate = float(mk.mean())
        constant = torch.full_like(
            zk, torch.logit(torch.tensor(pos_weight * rate / (pos_weight * rate + 1 - rate)))
        )
        prob, on = zk.sigmoid(), mk > 0.5
        near = dilate(on, NEAR_CELLS) & ~on
        far = ~(on | near)
        hit = prob > 0.5

        union = int((hit | on).sum())
        rows[cls.value] = {
            "positive_rate": round(rate, 4),
            "bce": round(bce(zk, mk, pos_weight), 4),
            "bce_constant": round(bce(constant, mk, pos_weight), 4),
            "p_on_lines": mean_where(prob, on),
            "p_near_lines": mean_where(prob, near),
            "p_elsewhere": mean_where(prob, far),
            "iou_at_0.5": round(int((hit & on).sum()) / union, 3) if union else None,
        }
    return rows


def collect(model, view, limit: int) -> dict[str, tuple[Tensor, Tensor]]:
    """-> {"fused": (logits, masks) on the ego grid, "rsu": (logits, masks) on the RSU grid, for the
    samples with roadside images, when the model has an RSU line head}."""
    loader = DataLoader(Subset(view, range(min(limit, len(view)))), batch_size=4, collate_fn=collate)
    out: dict[str, tuple[list, list]] = {"fused": ([], []), "rsu": ([], [])}
    with torch.no_grad():
        for batch in loader:
            last = forward_batch(model, batch, rsu_lines=True)[-1]
            targets = batch["targets"]
            out["fused"][0].append(last["bev_seg"])
            out["fused"][1].append(torch.stack([t["bev_mask"] for t in targets]))
            if "rsu_lines" in last:  # (Bp, K, Hr, Wr) for the items with roadside images
                out["rsu"][0].append(last["rsu_lines"])
                out["rsu"][1].append(torch.stack([targets[int(i)]["rsu_lines"] for i in last["rsu_index"]]))
    return {k: (torch.cat(z), torch.cat(m)) for k, (z, m) in out.items() if z}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("checkpoints/tiny-vi.pt"))
    parser.add_argument("--data", type=Path, default=Path("data/tiny"))
    parser.add_argument("--mode", choices=["v", "vi"], default="vi")
    parser.add_argument("--limit", type=int, default=80)
    parser.add_argument("--record", help="results/<name>.json to write (default: from the checkpoint)")
    args = parser.parse_args()
    model, _ = load_model(args.checkpoint)
    pos_weight = model.cfg.loss.seg_pos_weight
    view = MapDataset(V2IDataset(args.data, split="val"), model.cfg, args.mode, augment=False)
    heads = {}
    for head, (logits, masks) in collect(model, view, args.limit).items():
        heads[head] = {"samples": len(logits), "classes": class_rows(logits, masks, pos_weight)}
        for cls, r in heads[head]["classes"].items():
            print(
                f"{head:<6} {cls:<14} BCE {r['bce']:.3f} (constant {r['bce_constant']:.3f})  p on lines "
                f"{r['p_on_lines']}  near {r['p_near_lines']}  elsewhere {r['p_elsewhere']}  "
                f"IoU {r['iou_at_0.5']}"
            )
    name = args.record or f"bev_seg_{args.checkpoint.stem}_{args.mode}"
    result = {"checkpoint": str(args.checkpoint), "mode": args.mode, "near_cells": NEAR_CELLS, "heads": heads}
    # the fused head's rows stay where earlier files had them, for comparison across stages
    path = record(
        name, {**result, "samples": heads["fused"]["samples"], "classes": heads["fused"]["classes"]}
    )
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
