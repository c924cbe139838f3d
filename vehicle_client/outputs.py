"""What the vehicle writes: every frame's vector map and measurements (JSON lines, ego frame,
flushed a line a frame) and GeoJSON (world); and the report rebuilt from the lines alone, for a
vehicle killed before it could write its own (``v2i report``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO

import numpy as np

from shared.data.loader import V2IDataset
from shared.geometry import Pose
from shared.io import read_text, write_json_atomic
from shared.map_elements import MapElement
from shared.metrics.chamfer_ap import FrameVectors, evaluate
from shared.metrics.report import build_report
from shared.metrics.score import vector_json


def features(
    token: str, world_from_ego: Pose, items: list[tuple[MapElement, float]], show_score: float
) -> list[dict]:
    """A frame's elements scored at least ``show_score`` as GeoJSON features in world metres."""
    out = []
    for e, score in items:
        if score < show_score:
            continue
        world = np.round(world_from_ego.transform_points(e.points), 3).tolist()
        geometry = (
            {"type": "Polygon", "coordinates": [world + world[:1]]}
            if e.closed
            else {"type": "LineString", "coordinates": world}
        )
        properties = {"token": token, "cls": e.cls.value, "score": round(score, 4)}
        out.append({"type": "Feature", "geometry": geometry, "properties": properties})
    return out


def write_geojson(path: Path, feature_list: list[dict]) -> None:
    write_json_atomic(path, {"type": "FeatureCollection", "features": feature_list})


class MapWriter:
    def __init__(self, out: Path, show_score: float) -> None:
        out.mkdir(parents=True, exist_ok=True)
        self.lines: IO[str] = (out / "frames.jsonl").open("w")
        self.geojson_path = out / "map.geojson"
        self.features: list[dict] = []
        self.show_score = show_score

    def write(
        self,
        token: str,
        ts_us: int,
        world_from_ego: Pose,
        items: list[tuple[MapElement, float]],
        rsu: dict | None,
        measured: dict | None = None,
    ) -> None:
        """One frame: ``measured`` is its line of the report (Vehicle.record), so that the report
        can be rebuilt from these lines if the process dies."""
        vectors = [vector_json(e, s) for e, s in items]  # the v2i score format
        line = {"token": token, "ts_us": ts_us, "rsu": rsu, "vectors": vectors, "measured": measured}
        self.lines.write(json.dumps(line) + "\n")  # one write a frame: a kill cuts at most the last
        self.lines.flush()
        self.features += features(token, world_from_ego, items, self.show_score)

    def close(self) -> None:
        self.lines.close()
        write_geojson(self.geojson_path, self.features)


def read_frame_lines(path: Path) -> tuple[list[dict], int]:
    """The frames of a frames.jsonl, and how many lines at its end were cut short (0 or 1: a
    process killed while writing); ValueError naming the line for a bad line elsewhere."""
    lines = read_text(path, ValueError).splitlines()
    frames, cut = [], 0
    for number, text in enumerate(lines, 1):
        try:
            frames.append(json.loads(text))
        except json.JSONDecodeError:
            if number < len(lines):
                why = "not a JSON line (only the last may be cut short)"
                raise ValueError(f"{path}:{number}: {why}") from None
            cut = 1
    return frames, cut


def rebuild_report(path: Path, data: Path, map_path: Path | None = None, show_score: float = 0.0) -> dict:
    """The run report of a frames.jsonl, as far as its lines tell: accuracy against the dataset's
    GT, FPS, latency by stage, the frames that fused an RSU message. The message counts and
    sizes were the process's own and are not in the lines. With ``map_path``, the GeoJSON map
    of those frames is written there too (elements scored ``show_score`` or more)."""
    lines, cut = read_frame_lines(path)
    if not lines:
        raise ValueError(f"{path}: no finished frame in it")
    missing = [line["token"] for line in lines if line.get("measured") is None]
    if missing:
        raise ValueError(f"{path}: frame {missing[0]} has no measurements (written by an older vehicle)")
    ds = V2IDataset(data)
    tokens = {line["token"] for line in lines}
    samples = {s.token: s for s in ds if s.token in tokens}
    gt = {token: s.gt for token, s in samples.items()}
    unknown = sorted(tokens - set(gt))
    if unknown:
        raise ValueError(f"{path}: frame {unknown[0]} is not a sample of {data}")
    preds, gts, world = [], [], []
    for line in lines:
        token = line["token"]
        elements = [MapElement(v["cls"], np.asarray(v["pts"], dtype=np.float64)) for v in line["vectors"]]
        scores = [float(v["score"]) for v in line["vectors"]]
        preds.append(FrameVectors(token, elements, np.array(scores)))
        gts.append(FrameVectors(token, gt[token]))
        world += features(
            token, samples[token].ego_pose, list(zip(elements, scores, strict=True)), show_score
        )
    if map_path is not None:
        write_geojson(map_path, world)
    measured = [line["measured"] for line in lines]
    duration_s = (lines[-1]["ts_us"] - lines[0]["ts_us"]) / 1e6 + measured[-1]["frame_ms"] / 1e3
    counts = {"used": len({(r["rsu_id"], r["seq"]) for r in (line["rsu"] for line in lines) if r})}
    report = build_report(measured, counts, [], duration_s, evaluate(preds, gts))
    report["rebuilt_from"] = {"file": str(path), "lines_cut_short": cut}
    return report
