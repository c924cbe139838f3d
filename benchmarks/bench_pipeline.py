"""Every stage after the network pays for itself, or goes: mAP, ms per frame and lines of code as
the stages are added one at a time, and the two profiles the shipped files run.

    python -m benchmarks.bench_pipeline [--vi checkpoints/tiny-vi.pt] [--v checkpoints/tiny-v.pt]
        [--data data/tiny] [--timing-frames 40] [--rounds 3] [--record pipeline]

The network runs once per val frame, batch 1, as the vehicle runs it (``encode_ego`` and
``decode_map``, the RSU's message and ground tile made beforehand, as the RSU makes them). Every
row then runs the same network outputs through its ``MapPipeline``: once over all frames for its
mAP, and for its time over the first ``--timing-frames`` of them in drive order (whole drives, as
the map memory meets them), all rows in alternating rounds so that they see the same minutes of a
noisy machine. A frame's time is the network's median plus the
row's stages' median; 2 torch threads.
"""

from __future__ import annotations

import argparse
import ast
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from benchmarks.common import record
from shared.checkpoint import Checkpoint, load_pipeline
from shared.data.loader import V2IDataset
from shared.map_elements import MapClass
from shared.metrics.chamfer_ap import FrameVectors, evaluate
from shared.model.inputs import collate
from shared.pipeline.config import PipelineConfig
from shared.pipeline.ground_tile import batch_tiles
from shared.pipeline.map_memory import MapMemoryConfig
from shared.pipeline.pipeline import DrivePosition, FrameInputs, MapPipeline, tile_cells
from shared.training.data import MapDataset

ROOT = Path(__file__).resolve().parents[1]
DIVIDER = (MapClass.DIVIDER,)
# (name, what the stage adds to the row before it, the files that hold it: its module and fitter)
STAGES: list[tuple[str, dict, list[str]]] = [
    ("network: class probability, top 50", {"scores": "class"}, ["shared/pipeline/scores.py"]),
    ("+ BEV line evidence", {"scores": "line_evidence"}, []),
    (
        "+ rescorer (instead)",
        {"scores": "rescorer"},
        ["shared/pipeline/rescorer.py", "shared/training/fit_rescorer.py"],
    ),
    (
        "+ strip refiner, 1 pass",
        {"strip_passes": 1},
        [
            "shared/pipeline/strip_refiner.py",
            "shared/pipeline/ground_tile.py",
            "shared/training/fit_strip_refiner.py",
        ],
    ),
    (
        "+ crossing refiner, 1 pass",
        {"crossing_passes": 1},
        ["shared/pipeline/crossing_refiner.py", "shared/training/fit_crossing_refiner.py"],
    ),
    (
        "+ placement scorer",
        {"placement_scores": True},
        ["shared/pipeline/placement_scorer.py", "shared/training/fit_placement_scorer.py"],
    ),
    ("+ second crossing pass", {"crossing_passes": 2}, []),
    ("+ second strip pass", {"strip_passes": 2}, []),
    ("+ unsure divider points follow", {"fill_unsure": DIVIDER}, []),
    ("+ map memory (earlier frames)", {"memory": MapMemoryConfig()}, ["shared/pipeline/map_memory.py"]),
]


@dataclass
class Frame:
    """One val frame: the RSU message the vehicle fuses (None without one), the network's outputs
    and the stages' inputs."""

    token: str
    message: tuple[torch.Tensor, torch.Tensor] | None  # (message, grid_from_ego)
    outputs: list[dict[str, torch.Tensor]]
    inputs: FrameInputs

    def network(self, network: torch.nn.Module) -> list[dict[str, torch.Tensor]]:
        """The vehicle's half of the network on this frame: encode_ego, then decode_map."""
        x = self.inputs
        ego = network.encode_ego(x.front, x.front_intrinsics, x.cam_from_ego)
        return network.decode_map(ego, *(self.message or (None, None)))


def code_lines(path: str) -> int:
    """Lines of code in a file: not blank, not a comment, not a docstring."""
    source = (ROOT / path).read_text()
    docstrings = set()
    for node in ast.walk(ast.parse(source)):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr):
            value = body[0].value
            if isinstance(value, ast.Constant) and isinstance(value.value, str):
                docstrings.update(range(body[0].lineno, body[0].end_lineno + 1))
    lines = source.splitlines()
    return sum(
        1
        for i, line in enumerate(lines, 1)
        if line.strip() and not line.strip().startswith("#") and i not in docstrings
    )


@torch.no_grad()
def network_frames(pipeline: MapPipeline, ds: V2IDataset, mode: str, limit: int | None = None) -> list[Frame]:
    """Every frame of ``ds`` in drive order (the first ``limit``) through the network, batch 1,
    the RSU's message made beforehand as the RSU makes it."""
    network = pipeline.network
    view = MapDataset(ds, network.cfg, mode, augment=False)
    samples = [ds[i] for i in range(len(ds))]
    order = sorted(range(len(ds)), key=lambda i: (samples[i].sequence, samples[i].frame))[:limit]
    loader = DataLoader(torch.utils.data.Subset(view, order), batch_size=1, collate_fn=collate)
    cells = tile_cells(network.cfg, pipeline.heads.cfg) if mode == "vi" else None
    frames = []
    for i, batch in zip(order, loader, strict=True):
        present = batch["rsu_present"]
        message = None
        if bool(present.any()):
            cams = (batch[k] for k in ("rsu_images", "rsu_intrinsics", "rsu_cam_from_grid", "rsu_mask"))
            message = (network.encode_rsu(*cams), batch["grid_from_ego"])
        tiles = batch_tiles(batch, cells) if cells is not None else None
        s = samples[i]
        inputs = FrameInputs.of_batch(batch, tiles, [DrivePosition(s.sequence, s.frame, s.ego_pose)])
        frame = Frame(s.token, message, [], inputs)
        frame.outputs = frame.network(network)
        frames.append(frame)
    return frames


def run_maps(pipeline: MapPipeline, frames: list[Frame]) -> list[FrameVectors]:
    pipeline.drive = None  # the memory starts afresh
    out = []
    for f in frames:
        (items,) = pipeline.maps(f.outputs, f.inputs)
        out.append(FrameVectors(f.token, [e for e, _ in items], np.array([s for _, s in items])))
    return out


@torch.no_grad()
def timed_rounds(
    network: torch.nn.Module, pipelines: dict[str, MapPipeline], frames: list[Frame], rounds: int
) -> dict[str, dict[str, float]]:
    """Each pipeline's ms per frame over ``frames``, the network's with it, in alternating rounds:
    each round times the network, then every pipeline's stages, on the same frames. -> per name,
    "stages" and "frame" (network + stages) ms of the quickest round (what the machine gives
    when no neighbour takes its cores: these VMs slow down by up to 1.5x for minutes at a time)
    and "frame_median" over the rounds."""
    per_round: list[dict[str, float]] = []
    for _ in range(rounds):
        seen = {"network": [ms(lambda f=f: f.network(network)) for f in frames]}
        for name, pipeline in pipelines.items():
            pipeline.drive = None
            seen[name] = [ms(lambda f=f, p=pipeline: p.maps(f.outputs, f.inputs)) for f in frames]
        per_round.append({k: statistics.median(v) for k, v in seen.items()})
    out = {}
    for name in ["network", *pipelines]:
        totals = [r["network"] + (r[name] if name != "network" else 0.0) for r in per_round]
        best = int(np.argmin(totals))
        out[name] = {
            "stages": per_round[best][name] if name != "network" else 0.0,
            "frame": totals[best],
            "frame_median": statistics.median(totals),
        }
    return out


def ms(fn) -> float:
    start = time.perf_counter()
    fn()
    return (time.perf_counter() - start) * 1e3


def stage_rows() -> list[tuple[str, PipelineConfig, list[str]]]:
    """The cumulative rows of STAGES, each with its profile."""
    rows, settings = [], {}
    for name, adds, files in STAGES:
        settings = {**settings, **adds}
        rows.append((name, PipelineConfig(**settings), files))
    return rows


def measure(
    ckpt_path: Path,
    data: Path,
    mode: str,
    configs: dict[str, PipelineConfig],
    timing_frames: int,
    rounds: int,
    limit: int | None = None,
) -> tuple[dict[str, dict], int, Checkpoint]:
    """Each named profile on ``ckpt_path``'s network outputs for ``data`` val in ``mode`` (its
    first ``limit`` frames in drive order) -> ({name: {"mAP", "classes", "stages", "frame",
    "frame_median"}, "network": {...}}, the frame count, the checkpoint)."""
    base, ckpt = load_pipeline(ckpt_path, "default")
    frames = network_frames(base, V2IDataset(data, split="val"), mode, limit)
    pipelines = {k: MapPipeline(base.network, base.heads, cfg) for k, cfg in configs.items()}
    val = {s.token: s for s in V2IDataset(data, split="val")}
    gts = [FrameVectors(f.token, val[f.token].gt) for f in frames]
    out: dict[str, dict] = {}
    for name, pipeline in pipelines.items():
        metrics = evaluate(run_maps(pipeline, frames), gts)
        out[name] = {
            "mAP": metrics["mAP"],
            "classes": {k: round(v["AP"], 2) for k, v in metrics["classes"].items()},
        }
        print(f"{ckpt_path.name} {mode} {name:<40} mAP {metrics['mAP']:6.2f}", flush=True)
    # the first frames in drive order: whole drives, so that the map memory is timed as it runs
    timing = timed_rounds(base.network, pipelines, frames[:timing_frames], rounds)
    out["network"] = {}
    for name, times in timing.items():
        out[name].update(times)
    return out, len(frames), ckpt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vi", type=Path, default=Path("checkpoints/tiny-vi.pt"))
    parser.add_argument("--v", type=Path, default=Path("checkpoints/tiny-v.pt"))
    parser.add_argument("--data", type=Path, default=Path("data/tiny"))
    parser.add_argument(
        "--timing-frames", type=int, default=40, help="frames each row is timed on, per round"
    )
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--limit", type=int, help="only the first N val frames in drive order (a quick look)")
    parser.add_argument("--record", default="pipeline")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = stage_rows()
    _, vi_ckpt = load_pipeline(args.vi)
    profiles = {f"profile {k}": v for k, v in vi_ckpt.profiles.items()}
    configs = {name: cfg for name, cfg, _ in rows} | profiles
    run = (args.data, args.timing_frames, args.rounds, args.limit)
    vi, frames, _ = measure(args.vi, run[0], "vi", configs, *run[1:])
    _, v_ckpt = load_pipeline(args.v)
    v, _, _ = measure(args.v, run[0], "v", {f"profile {k}": c for k, c in v_ckpt.profiles.items()}, *run[1:])
    stages, before = [], 0.0
    for name, _, files in rows:
        r = vi[name]
        stages.append(
            {
                "name": name,
                "ms_per_frame": round(r["frame"], 2),
                "ms_per_frame_median": round(r["frame_median"], 2),
                "stage_ms": round(r["stages"] - before, 2),
                "mAP": round(r["mAP"], 2),
                "classes": r["classes"],
                "lines_of_code": {f: code_lines(f) for f in files},
            }
        )
        before = r["stages"]
    summary = {}
    for key in vi_ckpt.profiles:
        a, b = vi[f"profile {key}"], v[f"profile {key}"]
        summary[key] = {
            "fps_vi": round(1e3 / a["frame"], 2),
            "fps_v": round(1e3 / b["frame"], 2),
            "mAP_vi": round(a["mAP"], 2),
            "mAP_v": round(b["mAP"], 2),
            "fps_vi_median_round": round(1e3 / a["frame_median"], 2),
            "fps_v_median_round": round(1e3 / b["frame_median"], 2),
            "classes_vi": a["classes"],
            "classes_v": b["classes"],
            "pipeline": vi_ckpt.profiles[key].model_dump(mode="json"),
        }
    net = {"vi": round(vi["network"]["frame"], 2), "v": round(v["network"]["frame"], 2)}
    print(
        f"\nnetwork: {net['vi']:.1f} ms V&I, {net['v']:.1f} ms vehicle-only (batch 1, {args.threads} threads)"
    )
    print(f"{'stage':<42}{'ms/frame':>9}{'+ms':>8}{'mAP':>8}{'lines':>7}")
    for row in stages:
        lines = sum(row["lines_of_code"].values())
        print(
            f"{row['name']:<42}{row['ms_per_frame']:>9.1f}{row['stage_ms']:>8.1f}{row['mAP']:>8.2f}{lines:>7}"
        )
    for key, p in summary.items():
        print(
            f"profile {key:<8} V&I {p['fps_vi']:.2f} FPS {p['mAP_vi']:.2f} mAP   "
            f"vehicle-only {p['fps_v']:.2f} FPS {p['mAP_v']:.2f} mAP"
        )
    result = {
        "checkpoints": {"vi": str(args.vi), "v": str(args.v)},
        "data": str(args.data),
        "frames": frames,
        "timing": {
            "frames": args.timing_frames,
            "rounds": args.rounds,
            "threads": args.threads,
            "batch": 1,
            "ms_per_frame": "network + stages, the quickest of the alternating rounds",
        },
        "network_ms": net,
        "stages": stages,
        "profiles": summary,
    }
    print(f"recorded {record(args.record, result)}")


if __name__ == "__main__":
    main()
