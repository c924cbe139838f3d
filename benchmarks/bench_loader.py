"""Whether the training dataloader keeps a GPU fed at the paper preset (1920 x 1080 images).

Times `v2i train`'s own data path for the paper-r18 network (MapDataset in vi-dropout mode with
augmentation, collate, batch size and a fresh DataLoader per epoch exactly as train.py makes
them) with 0, 1, 2 and 4 workers, splits one worker's cost into its stages, and sets the
samples a second against what a paper-r18 training step consumes on a GPU: assumed from the
paper's figure below, or measured with --device cuda (forward, backward and optimizer step on
batches from the same loader).

    python -m benchmarks.bench_loader [--data data/paper-loader] [--samples 64] [--passes 3]
                                      [--workers 0 1 2 4] [--device cuda] [--precision bf16]

The dataset is generated once at the `paper` generator preset's image sizes (data/ is git-ignored)
and reused while its settings match.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import warnings
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from benchmarks.common import record
from shared.data.loader import V2IDataset
from shared.data.synthetic.config import GeneratorConfig, load_config
from shared.data.synthetic.generate import generate
from shared.model.config import PRECISION_NAMES
from shared.model.inputs import BATCH_TENSORS, Encoded, collate, encode, image_tensor, targets_of
from shared.model.v2i_hd import build_network
from shared.training.config import RunConfig, load_run_config
from shared.training.criterion import build_criterion
from shared.training.data import BatchForward, MapDataset, to_device
from shared.training.distributed import World
from shared.training.train import build_optimizer, epoch_loader, sparse_link, train_step

PRESET = "paper-r18"
# What a GPU consumes when none is measured. The paper gives inference only: V&I R18 at 18.8 FPS
# (batch 1, RTX 3090, Table 2). A training step costs about 3 forwards (backward ~2x forward), so
# a 3090 trains about 18.8 / 3 = 6.3 samples/s; a current data-centre GPU (H100 class) runs dense
# fp32/TF32 and bf16 convolutions about 3x a 3090, hence about 19 samples/s.
PAPER_FPS_3090 = 18.8
TRAIN_OVER_FORWARD = 3.0
MODERN_OVER_3090 = 3.0


def generator_config(samples: int) -> GeneratorConfig:
    """The paper preset's cameras (1920 x 1080 front and RSU) on a few intersections: small, but
    with the real per-sample cost; 8-frame drives so that vi-dropout's one-frame delay applies."""
    return load_config(
        "paper",
        intersections=4,
        val_intersections=1,
        train_samples=samples,
        val_samples=4,
        frames_per_sequence=8,
    )


def ensure_dataset(folder: Path, config: GeneratorConfig) -> Path:
    """Reuse ``folder`` when it was generated with ``config``; otherwise (re)generate it."""
    index = folder / "index.json"
    if index.is_file():
        made = json.loads(index.read_text()).get("generator", {}).get("config")
        if made == config.model_dump(mode="json"):
            return folder
    print(f"generating {config.train_samples} paper-size samples into {folder} (a few minutes, once)")
    generate(config, folder, workers=None, progress=False, overwrite=True)
    return folder


def train_dataset(folder: Path, run: RunConfig) -> MapDataset:
    """The train split as `v2i train` reads it: vi-dropout with augmentation and its link draws,
    uint8 images (normalized on the device)."""
    t = run.train
    split = V2IDataset(folder, split="train")
    return MapDataset(split, run.network, t.mode, augment=True, seed=t.seed, link=t, raw_images=True)


def train_loader(dataset: MapDataset, run: RunConfig, epoch: int, workers: int) -> DataLoader:
    """train.py's own loader of one epoch, in one process, on ``workers`` loader processes."""
    return epoch_loader(dataset, run.train, epoch, World(), torch.device("cpu"), workers=workers)


def time_workers(dataset: MapDataset, run: RunConfig, workers: int, passes: int) -> dict:
    """Samples/s with ``workers`` over ``passes`` epochs. Steady rate: each epoch after its first
    round of batches (one per worker, or one in the main process), so that worker start-up and
    the workers' synchronised first batches are left out; start-up is reported on its own."""
    warm = max(1, workers)
    steady_samples, steady_s, startups, epoch_rates = 0, 0.0, [], []
    for epoch in range(passes):
        start = time.perf_counter()
        stamps, sizes = [], []
        for batch in train_loader(dataset, run, epoch, workers):
            stamps.append(time.perf_counter())
            sizes.append(len(batch["tokens"]))
        if len(stamps) <= warm:
            raise SystemExit(f"error: {len(stamps)} batches an epoch is too few to time {workers} workers")
        startups.append(stamps[0] - start)
        steady_samples += sum(sizes[warm:])
        steady_s += stamps[-1] - stamps[warm - 1]
        epoch_rates.append(sum(sizes) / (stamps[-1] - start))
    return {
        "workers": workers,
        "samples_per_s": round(steady_samples / steady_s, 2),
        "epoch_samples_per_s": round(statistics.median(epoch_rates), 2),
        "first_batch_s": round(statistics.median(startups), 2),
        "timed_samples": steady_samples,
    }


STAGES = ("read_sample", "decode_jpeg", "rsu_targets", "encode", "to_tensor", "gt_targets")


def sample_stages(dataset: MapDataset, i: int) -> tuple[Encoded, list[float], int]:
    """MapDataset.__getitem__ step by step: the item, each stage's seconds (STAGES; the image and
    GT conversions are run once more on their own to split encode) and its image count."""
    cfg, ds = dataset.cfg, dataset.ds
    t0 = time.perf_counter()
    sample = ds[i]
    source = dataset.rsu_source(i, sample)
    views = [r.view for r in source.roadside] if source is not None else []
    t1 = time.perf_counter()
    rsu = [ds.load_image(v) for v in views]
    front = ds.load_image(sample.front)
    t2 = time.perf_counter()
    relevance, lines = dataset.rsu_targets(sample) if views and sample.rsu_grids else (None, None)
    t3 = time.perf_counter()
    item = encode(
        sample, front, rsu, cfg, rsu_views=views, rsu_relevance=relevance, rsu_lines=lines, raw=True
    )
    t4 = time.perf_counter()
    image_tensor(front, cfg.image_size, raw=True)
    for image in rsu:
        image_tensor(image, cfg.rsu_input_size, raw=True)
    t5 = time.perf_counter()
    targets_of(sample.gt, cfg.ego_bev.to_grid(), cfg.decoder.points)
    t6 = time.perf_counter()
    return item, [t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5], 1 + len(rsu)


def stage_costs(dataset: MapDataset, run: RunConfig) -> dict:
    """What workers=0 spends per sample, ms, over one epoch, batch by batch as the loader runs it."""
    acc = dict.fromkeys([*STAGES, "collate"], 0.0)
    n = images = 0
    batch_bytes = 0
    for indices in train_loader(dataset, run, 0, 0).batch_sampler:
        items = []
        for i in indices:
            item, seconds, count = sample_stages(dataset, i)
            items.append(item)
            images += count
            for key, dt in zip(STAGES, seconds, strict=True):
                acc[key] += dt
        start = time.perf_counter()
        batch = collate(items)
        acc["collate"] += time.perf_counter() - start
        batch_bytes = max(batch_bytes, sum(batch[k].nbytes for k in BATCH_TENSORS))
        n += len(indices)
    ms = {k: round(1e3 * v / n, 1) for k, v in acc.items()}
    # encode's own remainder: zero-filling the padded RSU slots, intrinsics, poses
    ms["encode_rest"] = round(ms["encode"] - ms["to_tensor"] - ms["gt_targets"], 1)
    ms["total"] = round(
        sum(ms[k] for k in ("read_sample", "decode_jpeg", "rsu_targets", "encode", "collate")), 1
    )
    return {
        "ms_per_sample": ms,
        "samples": n,
        "images_per_sample": round(images / n, 2),
        "batch_mb": round(batch_bytes / 1e6, 1),
    }


def assumed_demand(batch: int) -> dict:
    per_3090 = PAPER_FPS_3090 / TRAIN_OVER_FORWARD
    modern = per_3090 * MODERN_OVER_3090
    return {
        "samples_per_s": round(modern, 1),
        "step_s": round(batch / modern, 3),
        "rtx3090_samples_per_s": round(per_3090, 1),
        "source": (
            f"assumed, not measured: the paper's V&I R18 inference {PAPER_FPS_3090} FPS (batch 1, RTX "
            f"3090, Table 2), a training step ~{TRAIN_OVER_FORWARD:g}x a forward -> "
            f"{per_3090:.1f} samples/s on a 3090, and a current data-centre GPU (H100 class) "
            f"~{MODERN_OVER_3090:g}x a 3090"
        ),
    }


def train_steps(
    dataset: MapDataset, run: RunConfig, device: torch.device, precision: str, steps: int
) -> dict:
    """Real training steps of ``run``'s network, as train.py runs them, on batches from the same
    loader held on the device beforehand, so that the step alone is timed."""
    t = run.train
    held = [to_device(b, device) for b, _ in zip(train_loader(dataset, run, 0, 0), range(4), strict=False)]
    model = build_network(run.network).to(device)
    model.set_precision(precision)
    model.train()
    criterion = build_criterion(run.loss)
    optimizer, scheduler = build_optimizer(model, t, steps + 3)
    runner = BatchForward(model, sparse_link(t.rsu_sparse_prob, t.rsu_sparse_threshold))
    cuda = device.type == "cuda"

    def step(batch: dict) -> None:
        train_step(runner, model, criterion, run, optimizer, [batch], World(), device)
        scheduler.step()

    for k in range(3):  # cuDNN autotuning and the allocator's first growth
        step(held[k % len(held)])
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    for k in range(steps):
        step(held[k % len(held)])
    if cuda:
        torch.cuda.synchronize()
    step_s = (time.perf_counter() - start) / steps
    return {
        "device": torch.cuda.get_device_name(device) if cuda else "cpu",
        "precision": precision,
        "steps": steps,
        "step_s": round(step_s, 3),
        "samples_per_s": round(t.batch_size / step_s, 2),
        "peak_mb": round(torch.cuda.max_memory_allocated(device) / 2**20) if cuda else None,
        "source": f"measured: {steps} {PRESET} training steps of batch {t.batch_size}, {precision}",
    }


def verdict(rows: list[dict], demand: float, stages: dict) -> dict:
    """Which worker counts keep up, and how many cores of loading alone the demand takes at
    workers=0's cost a sample (what a machine needs, before any worker overhead)."""
    fed = [r["workers"] for r in rows if r["samples_per_s"] >= demand]
    return {
        "demand_samples_per_s": demand,
        "fed_by_workers": fed,
        "fewest_workers": min(fed, default=None),
        "cores_needed": round(demand * stages["ms_per_sample"]["total"] / 1e3, 1),
    }


def show(rows: list[dict], stages: dict, gpu: dict, fed: dict, cores: int) -> None:
    print(f"{'workers':>7} {'samples/s':>10} {'epoch samples/s':>16} {'first batch s':>14}")
    for r in rows:
        cells = (r["workers"], r["samples_per_s"], r["epoch_samples_per_s"], r["first_batch_s"])
        print(" ".join(f"{c:>{w}}" for c, w in zip(cells, (7, 10, 16, 14), strict=True)))
    ms = stages["ms_per_sample"]
    print(
        f"workers=0, ms/sample ({stages['images_per_sample']} images a sample, "
        f"{stages['batch_mb']} MB a batch): " + ", ".join(f"{k} {v}" for k, v in ms.items())
    )
    print(f"GPU demand {gpu['samples_per_s']} samples/s ({gpu['source']})")
    print(f"at workers=0's cost a sample, that demand takes {fed['cores_needed']} cores of loading alone")
    if fed["fewest_workers"] is None:
        print(f"no worker count keeps it fed on this machine ({cores} cores)")
    else:
        print(f"kept fed from {fed['fewest_workers']} worker(s) on this machine ({cores} cores)")
    if max(r["workers"] for r in rows) > cores:
        print(f"note: more workers than this machine's {cores} cores oversubscribe it")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/paper-loader"))
    parser.add_argument("--samples", type=int, default=64, help="train samples to generate")
    parser.add_argument("--passes", type=int, default=3, help="epochs timed per worker count")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2, 4])
    parser.add_argument("--device", choices=["cuda"], help="also time real training steps on this GPU")
    parser.add_argument("--precision", choices=PRECISION_NAMES, default="fp32", help="of the GPU steps")
    parser.add_argument("--steps", type=int, default=20, help="GPU steps timed")
    parser.add_argument("--record", default="loader", help="results/<name>.json to write")
    args = parser.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit(
            "error: --device cuda: this machine has no CUDA GPU; leave --device out to use the "
            "assumed GPU step rate"
        )
    # torch warns of more workers than cores: the table's note says so, once
    warnings.filterwarnings("ignore", message="This DataLoader will create")
    config = generator_config(args.samples)
    run = load_run_config(PRESET)
    folder = ensure_dataset(args.data, config)
    load_before = os.getloadavg()[0]
    stages = stage_costs(train_dataset(folder, run), run)
    # a fresh dataset each: train.py's workers start with an empty RSU-target cache every epoch
    rows = [time_workers(train_dataset(folder, run), run, w, args.passes) for w in args.workers]
    assumed = assumed_demand(run.train.batch_size)
    measured = None
    if args.device:
        dev = torch.device(args.device)
        measured = train_steps(train_dataset(folder, run), run, dev, args.precision, args.steps)
    gpu = measured or assumed
    cores = os.cpu_count() or 1
    fed = verdict(rows, gpu["samples_per_s"], stages)
    # other processes on the same cores slow every row alike: say how busy the machine was
    load = {"before": round(load_before, 2), "after": round(os.getloadavg()[0], 2)}
    print(f"1-minute load average {load['before']} before, {load['after']} after")
    show(rows, stages, gpu, fed, cores)
    path = record(
        args.record,
        {
            "preset": PRESET,
            "front_image": list(run.network.image_size),
            "rsu_image": list(run.network.rsu_input_size),
            "data": {
                "path": args.data.as_posix(),
                "train_samples": stages["samples"],
                "generator": config.model_dump(mode="json"),
            },
            "batch_size": run.train.batch_size,
            "mode": run.train.mode,
            "passes": args.passes,
            "loader": "train.py's: a fresh DataLoader each epoch, no persistent workers, prefetch 2, "
            "no pin_memory",
            "rows": rows,
            "stages": stages,
            "gpu": {"assumed": assumed, "measured": measured, "used": "measured" if measured else "assumed"},
            "fed": fed,
            "cores": cores,
            "load_average": load,
        },
    )
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
