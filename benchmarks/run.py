"""`make bench`: every benchmark in order, each timed, then docs/BENCHMARKS.md written from the results.

    python -m benchmarks.run [--only STEP ...] [--list]

Each step is one command; its time, commit and date go to benchmarks/results/bench_run.json
(steps not run keep their last entry), so that the report states what the full run takes. A
failing step stops the run with its name and exit code; the steps before it are recorded.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

from benchmarks.common import RESULTS, commit
from benchmarks.report import write

PY = [sys.executable, "-m"]
# (step, command): the order is the report's, the training first; data/tiny (the val set most of
# them read) is made by the Makefile's rule first
STEPS: list[tuple[str, list[str]]] = [
    ("tables-train", ["shared.cli", "recipe", "recipes/paper-tables.yaml", "--out", "runs/paper-tables"]),
    ("tables", ["benchmarks.bench_tables"]),
    ("attention", ["benchmarks.bench_attention", "--device", "cpu", "--repeats", "3"]),
    ("comm-fps", ["benchmarks.bench_comm_fps"]),
    ("codec", ["benchmarks.bench_codec"]),
    ("codec-drive", ["benchmarks.bench_codec", "--drive", "--record", "codec-drive"]),
    ("scale", ["benchmarks.bench_scale", "--rate-hz", "10"]),
    ("pipeline", ["benchmarks.bench_pipeline"]),
    ("gap", ["benchmarks.bench_gap", "--data", "data/tiny"]),
    ("gap-full", ["benchmarks.bench_gap", "--data", "data/tiny", "--profile", "full"]),
    ("fps", ["benchmarks.bench_fps", "--device", "cpu", "--precisions", "fp32", "bf16"]),
    ("fusion-cost", ["benchmarks.bench_fusion_cost"]),
    ("generator", ["benchmarks.bench_generator"]),
    ("loader", ["benchmarks.bench_loader"]),
    ("onnx", ["benchmarks.bench_onnx"]),
    ("signing", ["benchmarks.bench_signing"]),
    ("fuzz", ["benchmarks.bench_fuzz"]),
    ("trust", ["benchmarks.bench_trust"]),
    ("system", ["benchmarks.bench_system"]),
    ("tile", ["benchmarks.bench_tile"]),
    ("coverage", ["benchmarks.bench_coverage"]),
]
LOG = RESULTS / "bench_run.json"


def run(names: list[str]) -> None:
    log = json.loads(LOG.read_text()) if LOG.is_file() else {"steps": {}}
    for name, argv in STEPS:
        if name not in names:
            continue
        print(f"== {name}: python -m {' '.join(argv)}", flush=True)
        start = time.perf_counter()
        code = subprocess.call([*PY, *argv])
        if code != 0:
            raise SystemExit(
                f"error: benchmark step {name} failed (exit {code}); the steps before it are recorded"
            )
        seconds = round(time.perf_counter() - start, 1)
        log["steps"][name] = {"seconds": seconds, "commit": commit(), "date": time.strftime("%Y-%m-%d")}
        # in the order of STEPS, whatever order they were run in
        log["steps"] = {n: log["steps"][n] for n, _ in STEPS if n in log["steps"]}
        LOG.write_text(json.dumps(log, indent=2) + "\n")
        print(f"== {name}: {seconds / 60:.1f} min", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    names = [n for n, _ in STEPS]
    parser.add_argument("--only", nargs="+", choices=names, help="these steps (default: all)")
    parser.add_argument("--list", action="store_true", help="print the steps and their commands")
    args = parser.parse_args()
    if args.list:
        for name, argv in STEPS:
            print(f"{name:<14} python -m {' '.join(argv)}")
        return
    run(args.only or names)
    print(f"wrote {write(RESULTS, RESULTS.parents[1] / 'docs' / 'BENCHMARKS.md', names)}")


if __name__ == "__main__":
    main()
