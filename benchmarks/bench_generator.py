"""How many synthetic samples a second the generator writes (goal: >= 20 tiny samples/s on 2 cores).

Runs the real `generate` end to end (layout, texture painting, rendering, JPEG, JSON) into a
temporary folder and times it, for 1 worker and for all cores, side by side.

    python -m benchmarks.bench_generator [--preset tiny] [--train-samples N] [--val-samples N]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from benchmarks.common import record
from shared.data.synthetic.config import load_config
from shared.data.synthetic.generate import generate


def run(preset: str, train: int, val: int, workers: int) -> dict:
    config = load_config(preset, train_samples=train, val_samples=val)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        index = generate(config, Path(tmp), workers=workers, progress=False)
        seconds = time.perf_counter() - start
        size = sum(p.stat().st_size for p in Path(tmp).rglob("*") if p.is_file())
    n = len(index.samples)
    return {
        "workers": workers,
        "samples": n,
        "seconds": round(seconds, 2),
        "samples_per_s": round(n / seconds, 1),
        "mb_per_sample": round(size / n / 1e6, 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--train-samples", type=int, default=700)
    parser.add_argument("--val-samples", type=int, default=300)
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    rows = [run(args.preset, args.train_samples, args.val_samples, w) for w in sorted({1, cores})]
    for r in rows:
        print(
            f"{args.preset}: {r['samples']} samples, {r['workers']} worker(s): {r['seconds']} s "
            f"-> {r['samples_per_s']} samples/s ({r['mb_per_sample']} MB/sample)"
        )
    path = record(f"generator_{args.preset}", {"preset": args.preset, "runs": rows, "goal_samples_per_s": 20})
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
