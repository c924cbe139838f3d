"""The paper's Tables 2, 3 and 4 on the synthetic benchmark: every row of recipes/paper-tables.yaml
(trained from scratch at one equal step budget by `v2i recipe`) scored, timed and sized.

Per row: per-class chamfer AP and mAP on the val split of the recipe's dataset (the network's
own top 50 pairs by class probability, as the paper scores; no fitted stages), the vehicle's
frame FPS (batch 1, benchmarks/bench_fps.py's timing), the RSU's, the parameter count, and the
peak memory of a training process (a fresh process per row running a few steps: its peak RSS on
the CPU, torch's peak allocation on a GPU).

    v2i recipe recipes/paper-tables.yaml --out runs/paper-tables     # trains the rows (resumable)
    python -m benchmarks.bench_tables [--runs runs/paper-tables] [--limit N]

Records benchmarks/results/tables.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

from benchmarks.bench_fps import bench
from benchmarks.common import record
from shared.checkpoint import load_pipeline
from shared.pipeline.config import network_only
from shared.training.evaluate import run_evaluation
from shared.training.recipe import Recipe, load_recipe, result_of, stage_config
from shared.training.train import train

RECIPE = Path("recipes/paper-tables.yaml")
MEMORY_STEPS = 3  # training steps the memory probe runs (the first allocates the optimizer state)


def row_config(recipe: Recipe, name: str):
    """The RunConfig the recipe trains row ``name``'s (only) stage with, in fp32."""
    net = recipe.networks[name]
    return stage_config(recipe, net, net.stages[-1], bf16=False)


def training_peak_mb(name: str, data: Path, device: str) -> dict:
    """Peak memory of a fresh process training row ``name`` for MEMORY_STEPS steps: its peak RSS
    (MB), and on a GPU torch's peak allocation."""
    cmd = [sys.executable, "-m", "benchmarks.bench_tables", "--probe-memory", name, "--data", str(data)]
    proc = subprocess.Popen([*cmd, "--device", device], stdout=subprocess.PIPE, text=True)
    out = proc.stdout.read() if proc.stdout is not None else ""
    _, status, usage = os.wait4(proc.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"the memory probe of {name} failed (exit {os.waitstatus_to_exitcode(status)})")
    probe = json.loads(out.strip().splitlines()[-1])
    return {"peak_rss_mb": round(usage.ru_maxrss / 1024, 1), **probe}


def probe_memory(name: str, data: Path, device: str) -> None:
    """The child of ``training_peak_mb``: train a few steps, print the GPU peak as JSON."""
    cfg = row_config(load_recipe(RECIPE), name)
    with tempfile.TemporaryDirectory() as tmp:
        train(cfg, data, Path(tmp), device=device, max_steps=MEMORY_STEPS, progress=False)
    cuda = device.startswith("cuda")
    peak = round(torch.cuda.max_memory_allocated() / 2**20, 1) if cuda else None
    print(json.dumps({"gpu_peak_allocated_mb": peak}))


def score_row(name: str, checkpoint: Path, mode: str, data: Path, limit: int | None, device: str) -> dict:
    """mAP and per-class AP of one row's network on ``data``'s val split, its FPS and parameters."""
    profile = network_only("class")
    with tempfile.TemporaryDirectory() as tmp:
        metrics = run_evaluation(
            checkpoint, data, mode, Path(tmp), pictures=0, limit=limit, progress=False, profile=profile
        )
    pipeline, ckpt = load_pipeline(checkpoint, profile, device)
    timing = bench(name, pipeline, torch.device(device), iters=20)
    network = pipeline.network
    cfg = network.cfg
    return {
        "row": name,
        "mode": mode,
        "backbone": cfg.backbone.name,
        "view_transform": cfg.view_transform.kind,
        "self_attn": cfg.decoder.self_attn,
        "checkpoint": str(checkpoint),
        "frames": metrics["frames"],
        "AP": {k: round(c["AP"], 2) for k, c in metrics["classes"].items()},
        "mAP": round(metrics["mAP"], 2),
        # the vehicle's frame as it runs it: with the RSU message for V&I, alone for V
        "fps": timing["vehicle_vi" if mode == "vi" else "vehicle_only"]["fps"],
        "rsu_fps": timing["rsu_2cams"]["fps"],
        "params_m": round(sum(p.numel() for p in network.parameters()) / 1e6, 2),
        # how long the recipe took to train it (its own record; a resumed run's last part only)
        "train_s": ckpt.meta.get("seconds_this_run"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=Path("runs/paper-tables"), help="the recipe's --out")
    parser.add_argument("--limit", type=int, help="score the first N val frames only")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--record", default="tables", help="results/<name>.json")
    parser.add_argument("--probe-memory", metavar="ROW", help=argparse.SUPPRESS)
    parser.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.probe_memory:
        probe_memory(args.probe_memory, args.data, args.device)
        return
    recipe = load_recipe(RECIPE)
    data = args.runs / "data" / recipe.networks[next(iter(recipe.networks))].stages[-1].data
    missing = [n for n, net in recipe.networks.items() if not result_of(net, n, args.runs).is_file()]
    if missing:
        raise SystemExit(
            f"error: {args.runs}: row {missing[0]} is not trained "
            f"(run `v2i recipe {RECIPE} --out {args.runs}` first)"
        )
    rows = []
    for name, net in recipe.networks.items():
        stage = net.stages[-1]
        cfg = row_config(recipe, name)
        row = score_row(name, result_of(net, name, args.runs), net.mode, data, args.limit, args.device)
        row.update(training_peak_mb(name, data, args.device))
        row["budget"] = {"steps": stage.steps, "batch": cfg.train.batch_size, "data": stage.data}
        rows.append(row)
        print(
            f"{name:<18} mAP {row['mAP']:5.2f}  AP {row['AP']}  FPS {row['fps']:6.2f}  "
            f"{row['params_m']:5.2f} M params  peak RSS {row['peak_rss_mb']:.0f} MB",
            flush=True,
        )
    record(
        args.record,
        {
            "recipe": str(RECIPE),
            "runs": str(args.runs),
            "data": str(data),
            "split": "val",
            "scores": "class probability, top 50 pairs (no fitted stages)",
            "device": args.device,
            "threads": torch.get_num_threads(),
            "rows": rows,
        },
    )


if __name__ == "__main__":
    main()
