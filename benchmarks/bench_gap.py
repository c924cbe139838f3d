"""The V&I - vehicle-only gap with its uncertainty, on held-out val splits.

For each dataset: the V&I file with the RSU, the same file with the link down, and the
vehicle-only file, each through ``v2i evaluate``; each predictions file is read back and
matched once. Then V&I against each of the other two with the paired bootstrap of ``v2i score
--baseline --bootstrap``, resampling drives and, separately, intersections (the unit the
held-out claim is about; a val split has only a handful), and all three by how far ahead of the
ego the RSU grid's centre lies (the intersection's centre, for generated data): approaching,
near, in and past the intersection. The written files give ``v2i evaluate``'s own mAP to 1e-4.
All three run the files' ``--profile`` (default: each file's default).

    python -m benchmarks.bench_gap --data data/tiny data/unseen7 [--resamples 1000] [--profile full]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.common import record
from shared.data.loader import V2IDataset
from shared.metrics.bootstrap import DRIVE, bootstrap
from shared.metrics.chamfer_ap import DEFAULT_THRESHOLDS, FrameMatches, match_frames, pooled_ap, summarize
from shared.metrics.score import load_frames
from shared.pipeline.config import PROFILE_NAMES
from shared.training.evaluate import run_evaluation

INTERSECTION = r"^(int\d+)_"  # the generator's tokens: int<k>_d<drive>_f<frame>
RUNS = {"vi": ("vi", "vi"), "link_down": ("vi", "v"), "vehicle_only": ("v", "v")}  # (file, mode)
# where the intersection's centre lies, metres ahead of the ego (x): approaching, near, in, past
BANDS = {
    "approach (20.. m)": (20.0, np.inf),
    "near (8..20)": (8.0, 20.0),
    "in (-8..8)": (-8.0, 8.0),
    "past (..-8)": (-np.inf, -8.0),
}


def centre_ahead(data: Path) -> dict[str, float]:
    """token -> x of the (first) RSU grid's centre in the ego frame, for the val samples with an RSU."""
    ds = V2IDataset(data, split="val")
    out = {}
    for i in range(len(ds)):
        s = ds[i]
        if s.rsu_grids:
            centre = s.rsu_grids[0].world_from_grid.transform_points(np.zeros((1, 3)))
            out[s.token] = float(s.ego_pose.inverse().transform_points(centre)[0, 0])
    return out


def match_runs(preds: dict[str, Path], gt: Path) -> dict[str, list[FrameMatches]]:
    """Each run's predictions file matched once against the GT, at the paper's thresholds."""
    gt_frames = load_frames(gt, "gt")
    return {
        run: match_frames(load_frames(path, "prediction"), gt_frames, DEFAULT_THRESHOLDS)
        for run, path in preds.items()
    }


def by_band(matches: dict[str, list[FrameMatches]], ahead: dict[str, float]) -> dict:
    """mAP of each run on the frames of each band (pooled within the band)."""
    tokens = [m.token for m in matches["vi"]]
    out = {}
    for name, (lo, hi) in BANDS.items():
        idx = [i for i, t in enumerate(tokens) if t in ahead and lo <= ahead[t] < hi]
        row: dict = {"frames": len(idx)}
        for run, m in matches.items():
            row[run] = round(float(pooled_ap([m[i] for i in idx], len(DEFAULT_THRESHOLDS)).mean()), 2)
        out[name] = row
    return out


def compare(matches: dict[str, list[FrameMatches]], resamples: int) -> dict:
    """V&I against each baseline, with intervals over drives and over intersections."""
    vi_map = summarize(matches["vi"], DEFAULT_THRESHOLDS)["mAP"]
    out: dict = {}
    for name in ("link_down", "vehicle_only"):
        base_map = summarize(matches[name], DEFAULT_THRESHOLDS)["mAP"]
        row: dict = {
            "vi_mAP": round(vi_map, 2),
            "baseline_mAP": round(base_map, 2),
            "difference": round(vi_map - base_map, 2),
        }
        for unit, pattern in (("drive", DRIVE), ("intersection", INTERSECTION)):
            boot = bootstrap(
                matches["vi"], len(DEFAULT_THRESHOLDS), resamples, pattern=pattern, baseline=matches[name]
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
    parser.add_argument("--profile", choices=PROFILE_NAMES, default="default", help="the files' profile")
    parser.add_argument("--record", help="results/<name>.json to write (default gap, or gap-PROFILE)")
    args = parser.parse_args()
    if args.record is None:
        args.record = "gap" if args.profile == "default" else f"gap-{args.profile}"
    files = {"vi": args.vi, "v": args.v}
    sets = {}
    with tempfile.TemporaryDirectory() as tmp:
        for data in args.data:
            preds = {}
            for run, (file, mode) in RUNS.items():
                out = Path(tmp) / data.name / run
                run_evaluation(files[file], data, mode, out, pictures=0, progress=False, profile=args.profile)
                preds[run] = out / "predictions.json"
            matches = match_runs(preds, Path(tmp) / data.name / "vi" / "gt.json")
            sets[str(data)] = compare(matches, args.resamples)
            sets[str(data)]["by_intersection_distance"] = bands = by_band(matches, centre_ahead(data))
            for name, row in bands.items():
                runs = "  ".join(f"{r} {row[r]:.2f}" for r in RUNS)
                print(f"{data} {name}: {row['frames']} frames  {runs}", flush=True)
            for name in ("link_down", "vehicle_only"):
                row = sets[str(data)][name]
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
            "thresholds": list(DEFAULT_THRESHOLDS),
            "profile": args.profile,
            "sets": sets,
        },
    )
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
