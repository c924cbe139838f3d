"""How many of a frame's elements the refiner needs to move: mAP with the best K refined.

The network runs once per batch; its kept elements are then placed with the fitted refiner on
the best K of each frame (``v2i evaluate --refine-top-k K``; 0: all), and with none
(``--no-refine``), all scored on the same frames. The refiner's cost grows with K
(``bench_fps``' ``refiner_ms``); this says what each K buys.

    python -m benchmarks.bench_refine_top_k --checkpoint checkpoints/tiny-vi.pt --mode vi
        --data data/tiny data/tiny-s13 data/tiny-s15 [--k 3 5 10 20 0] [--record refine-top-k]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from benchmarks.common import record
from shared.data.loader import V2IDataset
from shared.metrics.chamfer_ap import FrameVectors, evaluate
from shared.model.inputs import collate
from shared.training.checkpoint import load_model
from shared.training.data import MapDataset
from shared.training.evaluate import frame_vectors
from shared.training.train import forward_batch, to_device


def top_k_scores(checkpoint: Path, data: Path, mode: str, ks: list[int]) -> dict[str, float]:
    """One val split -> {"none": mAP unrefined, "K": mAP with each frame's best K refined}."""
    model, _ = load_model(checkpoint, torch.device("cpu"))
    if model.refiner is None:
        raise SystemExit(f"--checkpoint {checkpoint}: has no fitted refiner (v2i refine)")
    ds = V2IDataset(data, split="val")
    view = MapDataset(ds, model.cfg, mode, augment=False)
    runs: dict[str, list[FrameVectors]] = {"none": [], **{str(k): [] for k in ks}}
    with torch.no_grad():
        for batch in tqdm(DataLoader(view, batch_size=4, collate_fn=collate), desc=data.name):
            batch = to_device(batch, torch.device("cpu"))
            outputs = forward_batch(model, batch)
            runs["none"] += frame_vectors(model, outputs, batch, refine=False)
            for k in ks:
                runs[str(k)] += frame_vectors(model, outputs, batch, refine_top_k=k)
    gts = [FrameVectors(s.token, s.gt) for s in (ds[i] for i in range(len(ds)))]
    return {name: round(evaluate(preds, gts)["mAP"], 2) for name, preds in runs.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("checkpoints/tiny-vi.pt"))
    parser.add_argument("--mode", choices=["v", "vi"], default="vi")
    parser.add_argument("--data", type=Path, nargs="+", required=True)
    parser.add_argument("--k", type=int, nargs="+", default=[3, 5, 10, 20, 0], help="0: all of them")
    parser.add_argument("--record", default="refine-top-k")
    args = parser.parse_args()
    sets = {str(d): top_k_scores(args.checkpoint, d, args.mode, args.k) for d in args.data}
    print(f"{'refined per frame':<18}" + "".join(f"{Path(d).name:>14}" for d in sets))
    for name in ["none", *map(str, args.k)]:
        label = "all" if name == "0" else name
        print(f"{label:<18}" + "".join(f"{scores[name]:>14.2f}" for scores in sets.values()))
    result = {"checkpoint": str(args.checkpoint), "mode": args.mode, "mAP": sets}
    print(f"recorded {record(args.record, result)}")


if __name__ == "__main__":
    main()
