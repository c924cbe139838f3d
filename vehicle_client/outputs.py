"""What the vehicle writes: every frame's vector map (JSON lines, ego frame) and GeoJSON (world)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import IO

import numpy as np

from shared.geometry import Pose
from shared.io import write_json_atomic
from shared.map_elements import MapElement
from shared.metrics.score import vector_json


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
    ) -> None:
        vectors = [vector_json(e, s) for e, s in items]  # the v2i score format
        self.lines.write(json.dumps({"token": token, "ts_us": ts_us, "rsu": rsu, "vectors": vectors}) + "\n")
        self.lines.flush()
        for e, s in items:
            if s < self.show_score:
                continue
            world = np.round(world_from_ego.transform_points(e.points), 3).tolist()
            geometry = (
                {"type": "Polygon", "coordinates": [world + world[:1]]}
                if e.closed
                else {"type": "LineString", "coordinates": world}
            )
            self.features.append(
                {
                    "type": "Feature",
                    "geometry": geometry,
                    "properties": {"token": token, "cls": e.cls.value, "score": round(s, 4)},
                }
            )

    def close(self) -> None:
        self.lines.close()
        write_json_atomic(self.geojson_path, {"type": "FeatureCollection", "features": self.features})
