"""The map memory's settings, on predictions already made: mAP and time for every combination asked.

The memory runs after the network (shared/map_memory.py), so one ``v2i evaluate`` per model
gives the single-frame predictions and this script replays them through each setting; no
network runs. Pick settings on a dataset the report sets do not share (the shipped defaults
came from ``data/tune20``, docs/RESULTS.md):

    v2i evaluate --checkpoint checkpoints/tiny-vi.pt --data data/tune20 --mode vi --out vi.json
    v2i evaluate --checkpoint checkpoints/tiny-v.pt --data data/tune20 --mode v --out v.json
    python -m benchmarks.bench_memory_settings --data data/tune20 --predictions vi/predictions.json
        v/predictions.json [--decay 0.8 0.9] [--merge-m 1.0] [--confirm 0 1] [--fuse 0 0.5]
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

from benchmarks.common import record
from shared.data.loader import V2IDataset
from shared.geometry.bev import BevGrid
from shared.map_memory import MapMemoryConfig, with_memory
from shared.metrics.chamfer_ap import FrameVectors, evaluate
from shared.metrics.score import load_frames
from shared.training.checkpoint import config_of, read


def settings_table(
    data: Path, predictions: list[Path], grid: dict[str, list[float]], bev: BevGrid
) -> list[dict]:
    """Each combination of ``grid``'s values -> a row: the settings, each predictions file's mAP
    with them, their sum, and the memory's mean time a frame (the rows best first; "single" is
    each file without the memory)."""
    ds = V2IDataset(data, split="val")
    samples = [ds[i] for i in range(len(ds))]
    gts = [FrameVectors(s.token, s.gt) for s in samples]
    drives = [(s.sequence, s.frame, s.ego_pose) for s in samples]
    runs = []
    for path in predictions:
        by_token = {f.token: f for f in load_frames(path, "prediction")}
        missing = [s.token for s in samples if s.token not in by_token]
        if missing:
            raise SystemExit(f"{path}: no prediction for {missing[0]} of {data}'s val split")
        runs.append([by_token[s.token] for s in samples])
    rows = [{"settings": "single", "mAP": [round(evaluate(r, gts)["mAP"], 2) for r in runs]}]
    for values in itertools.product(*grid.values()):
        cfg = MapMemoryConfig(**dict(zip(grid, values, strict=True)))
        scores, seconds = [], 0.0
        for frames in runs:
            start = time.perf_counter()
            remembered = with_memory(frames, drives, cfg, bev)
            seconds += time.perf_counter() - start
            scores.append(round(evaluate(remembered, gts)["mAP"], 2))
        ms = round(seconds / (len(runs) * max(len(samples), 1)) * 1e3, 2)
        rows.append({"settings": cfg.model_dump(mode="json"), "mAP": scores, "ms_per_frame": ms})
        print(f"{scores} {ms} ms a frame {cfg.model_dump(mode='json')}", flush=True)
    for row in rows:
        row["sum"] = round(sum(row["mAP"]), 2)
    return sorted(rows, key=lambda r: -r["sum"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True, help="the dataset the predictions are of")
    parser.add_argument("--predictions", type=Path, nargs="+", required=True, help="v2i evaluate outputs")
    parser.add_argument("--decay", type=float, nargs="+", default=[0.8])
    parser.add_argument("--merge-m", type=float, nargs="+", default=[1.0])
    parser.add_argument("--confirm", type=float, nargs="+", default=[0.0, 1.0])
    parser.add_argument("--fuse", type=float, nargs="+", default=[0.0, 0.5])
    parser.add_argument(
        "--checkpoint", type=Path, default=Path("checkpoints/tiny-vi.pt"), help="whose ego BEV to clip to"
    )
    parser.add_argument("--record", default="memory-settings")
    args = parser.parse_args()
    grid = {"decay": args.decay, "merge_m": args.merge_m, "confirm": args.confirm, "fuse": args.fuse}
    bev = config_of(args.checkpoint, read(args.checkpoint)).ego_bev.to_grid()  # no network needed
    rows = settings_table(args.data, args.predictions, grid, bev)
    print("best first (mAP of each predictions file, their sum):")
    for row in rows[:8]:
        print(f"  {row['mAP']} {row['sum']:.2f}  {row.get('ms_per_frame', '-')} ms  {row['settings']}")
    result = {"data": str(args.data), "predictions": [str(p) for p in args.predictions], "rows": rows}
    print(f"recorded {record(args.record, result)}")


if __name__ == "__main__":
    main()
