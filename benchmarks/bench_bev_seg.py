"""Does the fused BEV know where the lines are? The auxiliary line-mask head, against a constant.

For a checkpoint on a val split: the head's BCE against the best constant prediction per class
(the class's positive rate, same pos_weight), and the mean probability it gives to GT line
cells and to all other cells. A head no better than the constant means the BEV features do not
localize the markings, whatever the decoder makes of them.

    python -m benchmarks.bench_bev_seg --checkpoint checkpoints/tiny-vi.pt --data data/tiny [--mode vi]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Subset

from benchmarks.common import record
from shared.data.loader import V2IDataset
from shared.map_elements import CLASSES
from shared.model.inputs import collate
from shared.training.checkpoint import load_model
from shared.training.data import MapDataset
from shared.training.train import forward_batch


def bce(logits: torch.Tensor, target: torch.Tensor, pos_weight: float) -> float:
    return float(F.binary_cross_entropy_with_logits(logits, target, pos_weight=torch.tensor(pos_weight)))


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
    loader = DataLoader(Subset(view, range(min(args.limit, len(view)))), batch_size=4, collate_fn=collate)
    logits, masks = [], []
    with torch.no_grad():
        for batch in loader:
            logits.append(forward_batch(model, batch)[-1]["bev_seg"])
            masks.append(torch.stack([t["bev_mask"] for t in batch["targets"]]))
    z, m = torch.cat(logits), torch.cat(masks)  # (S, K, He, We)
    rows = {}
    for cls in CLASSES:
        zk, mk = z[:, cls.index], m[:, cls.index]
        rate = float(mk.mean())
        constant = torch.full_like(
            zk, torch.logit(torch.tensor(pos_weight * rate / (pos_weight * rate + 1 - rate)))
        )
        prob, on = zk.sigmoid(), mk > 0
        rows[cls.value] = {
            "positive_rate": round(rate, 4),
            "bce": round(bce(zk, mk, pos_weight), 4),
            "bce_constant": round(bce(constant, mk, pos_weight), 4),
            "p_on_lines": round(float(prob[on].mean()), 3) if bool(on.any()) else None,
            "p_elsewhere": round(float(prob[~on].mean()), 3),
        }
        r = rows[cls.value]
        print(
            f"{cls.value:<14} BCE {r['bce']:.3f} (constant {r['bce_constant']:.3f})  "
            f"p on lines {r['p_on_lines']}  elsewhere {r['p_elsewhere']}"
        )
    name = args.record or f"bev_seg_{args.checkpoint.stem}_{args.mode}"
    path = record(
        name, {"checkpoint": str(args.checkpoint), "mode": args.mode, "samples": len(z), "classes": rows}
    )
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
