"""How finely each camera can place a map element: ground metres per image pixel and per feature
cell, measured across the element, for the front camera and for the best RSU camera.

Chamfer AP at 0.2 / 0.5 m asks for placement errors below those. A camera places a line only
as finely as one pixel spans on the ground across it, and the network sees one feature cell
of the backbone's stride: for a crossing or stop line ahead of the car, "across" is depth,
which a camera 1.5 m above the road resolves poorly at 15-25 m; an RSU camera several metres
up looks down on it. For every GT point in view: the ground distance along the element's
normal that moves its image by one pixel (projection Jacobian by finite differences); the
best camera of each side; per element the median over its points; per class the median over
elements and the share of elements one feature cell resolves to 0.5 m. For each preset's (and
each model YAML's) input sizes, front and RSU, and feature stride, with the dataset's
calibrations (scaled to those input sizes).

    python -m benchmarks.bench_resolution --data data/tiny [--split val] [--every 5]
        [--presets tiny paper-r18] [--configs deploy/tiny-ipm-rsu1m-rsu512.yaml]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from benchmarks.bench_coverage import project_ground
from benchmarks.common import record
from shared.data.loader import V2IDataset
from shared.data.sample import Sample
from shared.map_elements import CLASSES, MapElement, clip_elements
from shared.model.backbone import feature_stride
from shared.model.config import load_model_config

STEP_M = 0.05  # finite-difference step along the normal
POINTS = 20  # per element
SIDES = ("front", "rsu", "either")
InputSizes = tuple[tuple[int, int], tuple[int, int]]  # (H, W) of the front camera, of the RSU cameras


def normals(points: np.ndarray, closed: bool) -> np.ndarray:
    """(P, 2) resampled points -> (P, 2) unit normals (tangent by central differences)."""
    if closed:
        tangent = np.roll(points, -1, 0) - np.roll(points, 1, 0)
    else:
        tangent = np.gradient(points, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True).clip(min=1e-9)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def metres_per_pixel(points: np.ndarray, normal: np.ndarray, sample: Sample, sizes: InputSizes) -> np.ndarray:
    """(P, 2) ego-frame ground points and normals -> (1 + Nr, P) ground metres per pixel across
    the element in each camera (front first), inf where the point is out of view."""
    base = np.concatenate([points, points + STEP_M * normal])  # (2P, 2)
    uv, valid = project_ground(base, sample, *sizes)  # (1 + Nr, 2P, 2), (1 + Nr, 2P)
    p = len(points)
    shift_px = np.linalg.norm(uv[:, p:] - uv[:, :p], axis=-1)  # (1 + Nr, P)
    seen = valid[:, :p] & valid[:, p:] & (shift_px > 1e-9)
    return np.where(seen, STEP_M / np.where(seen, shift_px, 1.0), np.inf)


def element_resolution(element: MapElement, sample: Sample, sizes: InputSizes) -> dict[str, float]:
    """Median over the element's points of the best camera's m/px, per side (inf: never in view)."""
    pts = element.resampled(POINTS)
    m_per_px = metres_per_pixel(pts, normals(pts, element.closed), sample, sizes)
    best = {
        "front": m_per_px[0],
        "rsu": m_per_px[1:].min(0) if len(m_per_px) > 1 else np.full(len(pts), np.inf),
    }
    best["either"] = np.minimum(best["front"], best["rsu"])
    return {
        side: float(np.median(v[np.isfinite(v)])) if np.isfinite(v).any() else np.inf
        for side, v in best.items()
    }


def summarize(values: list[float], stride: int) -> dict:
    seen = np.array([v for v in values if np.isfinite(v)])
    if len(seen) == 0:
        return {"elements_seen": 0}
    return {
        "elements_seen": len(seen),
        "median_m_per_px": round(float(np.median(seen)), 3),
        "median_m_per_feature": round(float(np.median(seen)) * stride, 3),
        "share_feature_le_0.5m": round(float(np.mean(seen * stride <= 0.5)), 3),
        "share_px_le_0.2m": round(float(np.mean(seen <= 0.2)), 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/tiny"))
    parser.add_argument("--split", default="val")
    parser.add_argument("--every", type=int, default=5, help="use every N-th sample")
    parser.add_argument("--presets", nargs="+", default=["tiny", "paper-r18"])
    parser.add_argument(
        "--configs",
        nargs="*",
        type=Path,
        default=[Path("deploy/tiny-ipm-rsu1m-rsu512.yaml")],
        help="model YAML files on the tiny preset, as more rows (named by the file)",
    )
    args = parser.parse_args()
    ds = V2IDataset(args.data, split=args.split)
    samples = [ds[i] for i in range(0, len(ds), args.every)]
    results = {}
    models = {p: load_model_config(p) for p in args.presets}
    models.update({path.stem: load_model_config("tiny", path) for path in args.configs})
    for preset, cfg in models.items():
        grid, stride = cfg.ego_bev.to_grid(), feature_stride(cfg.backbone.stages)
        sizes = (tuple(cfg.image_size), tuple(cfg.rsu_input_size))
        per_class: dict[str, dict[str, list[float]]] = {c.value: {s: [] for s in SIDES} for c in CLASSES}
        for sample in samples:
            for element in clip_elements(sample.gt, grid.x_range, grid.y_range):
                for side, value in element_resolution(element, sample, sizes).items():
                    per_class[element.cls.value][side].append(value)
        results[preset] = {
            "image_size": list(cfg.image_size),
            "rsu_image_size": list(cfg.rsu_input_size),
            "feature_stride": stride,
            "classes": {
                c: {s: summarize(v, stride) for s, v in sides.items()} for c, sides in per_class.items()
            },
        }
        (h, w), (hr, wr) = sizes
        print(f"{preset}: input {w}x{h} (RSU {wr}x{hr}), feature stride {stride}")
        print(f"  {'class':<13}{'side':<8}{'seen':>6}{'m/px':>8}{'m/cell':>8}{'cell<=0.5m':>12}")
        for c, sides in results[preset]["classes"].items():
            for s, r in sides.items():
                if r["elements_seen"]:
                    print(
                        f"  {c:<13}{s:<8}{r['elements_seen']:>6}{r['median_m_per_px']:>8.2f}"
                        f"{r['median_m_per_feature']:>8.2f}{r['share_feature_le_0.5m']:>12.0%}"
                    )
    path = record(
        "resolution",
        {"data": str(args.data), "split": args.split, "samples": len(samples), "presets": results},
    )
    print(f"recorded {path}")


if __name__ == "__main__":
    main()
