"""The V&I - vehicle-only gap with its uncertainty, on held-out val splits.

For each dataset: the V&I file with the RSU, the same file with the link down, and the
vehicle-only file, each through ``v2i evaluate``; then ``v2i score --baseline --bootstrap``
of V&I against each of the other two, resampling drives and, separately, intersections (the
unit the held-out claim is about; a val split has only a handful). Scored from the written
predictions files, whose rounding (3 decimals of a metre, 4 of a score) moves an mAP by about
0.001 from ``v2i evaluate``'s own.

    python -m benchmarks.bench_gap --data data/tiny data/unseen7 [--resamples 1000]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from benchmarks.common import record
from shared.metrics.bootstrap import DRIVE
from shared.metrics.score import score_files
from shared.training.evaluate import run_evaluation

INTERSECTION = r"^(int\d+)_"  # the generator's tokens: int<k>_d<drive>_f<frame>
RUNS = {"vi": ("vi", "vi"), "link_down": ("vi", "v"), "vehicle_only": ("v", "v")}  # (file, mode)


def compare(preds: dict[str, Path], gt: Path, resamples: int) -> dict:
    """V&I against each baseline, with intervals over drives and over intersections."""
    out: dict = {}
    for name in ("link_down", "vehicle_only"):
        row: dict = {}
        for unit, pattern in (("drive", DRIVE), ("intersection", INTERSECTION)):
            m = score_files(preds["vi"], gt, baseline_path=preds[name], resamples=resamples, group=pattern)
            boot = m["bootstrap"]
            row.update(
                vi_mAP=round(m["mAP"], 2),
                baseline_mAP=round(m["baseline"]["mAP"], 2),
                difference=round(m["baseline"]["difference"], 2),
            )
            row[unit] = {
                "groups": boot["groups"],
                "vi_mAP_ci95": boot["mAP_ci95"],
                "baseline_mAP_ci95": boot["baseline_mAP_ci95"],
                "difference_ci95": boot["difference_ci95"],
                "difference_at_or_below_zero": boot["difference_at_or_below_zero"],
            }
        out[name] = row
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vi", type=Path, default=Path("checkpoints/tiny-vi.pt"))
    parser.add_argument("--v", type=Path, default=Path("checkpoints/tiny-v.pt"))
    parser.add_argument("--data", type=Path, nargs="+", default=[Path("data/tiny")])
    parser.add_argument("--resamples", type=int, default=1000)
    parser.add_argument("--record", default="gap", help="results/<name>.json to write")
    args = parser.parse_args()
    files = {"vi": args.vi, "v": args.v}
    sets = {}
    with tempfile.TemporaryDirectory() as tmp:
        for data in args.data:
            preds = {}
            for run, (file, mode) in RUNS.items():
                out = Path(tmp) / data.name / run
                run_evaluation(files[file], data, mode, out, pictures=0, progress=False)
                preds[run] = out / "predictions.json"
            sets[str(data)] = compare(preds, Path(tmp) / data.name / "vi" / "gt.json", args.resamples)
            for name, row in sets[str(data)].items():
                print(
                    f"{data} V&I {row['vi_mAP']:.2f} vs {name} {row['baseline_mAP']:.2f}: "
                    f"{row['difference']:+.2f}, 95% over {row['drive']['groups']} drives "
                    f"{row['drive']['difference_ci95']}, over {row['intersection']['groups']} "
                    f"intersections {row['intersection']['difference_ci95']}",
                    flush=True,
                )
    path = record(
        args.record,
        {
            "checkpoints": {k: str(v) for k, v in files.items()},
            "resamples": args.resamples,
            "thresholds": [0.2, 0.5, 1.0],
            "sets": sets,
        },
    )
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
