"""docs/BENCHMARKS.md from results files: every section rendered from its JSON, every plot
written, and a missing result named with the command that makes it."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

from benchmarks.common import RESULTS
from benchmarks.report import write
from benchmarks.run import STEPS

MACHINE = {"cpu": "Test CPU", "cores": 2, "gpu": None, "python": "3.11"}


def stamp(name: str, body: dict) -> dict:
    return {"benchmark": name, "date": "2026-12-24", "commit": "abc1234", "machine": MACHINE, **body}


def table_row(row: str, mode: str, backbone: str, view: str, attn: str, m: float) -> dict:
    return {
        "row": row,
        "mode": mode,
        "backbone": backbone,
        "view_transform": view,
        "self_attn": attn,
        "frames": 400,
        "AP": {"ped_crossing": m, "divider": m + 1, "stop_line": m + 2},
        "mAP": m + 1,
        "fps": 9.5,
        "rsu_fps": 11.0,
        "params_m": 4.4,
        "peak_rss_mb": 2000.0 + m,
        "budget": {"steps": 150, "batch": 4, "data": "tiny"},
    }


def comm_row(profile: str, mode: str, ratio: float) -> dict:
    return {
        "profile": profile,
        "sync": mode == "sync",
        "mode": mode,
        "frames": 100,
        "fps_compute": 8.0,
        "fps_end_to_end": 8.0 * ratio,
        "ratio": ratio,
        "latency_ms": {"p50": 120.0, "p99": 200.0},
        "stages_ms": {"link": {"p50": 5.0, "p99": 9.0}, "wait": {"p50": 1.0, "p99": 2.0}},
        "bytes_per_message": 38000.0,
        "used": 90,
        "stale": 3,
        "mAP": 40.0,
    }


def scale_row(routers: int, rsus: int, vehicles: int) -> dict:
    return {
        "routers": routers,
        "rsus": rsus,
        "vehicles": vehicles,
        "delivered_per_s": 10.0 * rsus * vehicles,
        "latency_ms": {"p50": 2.0, "p99": 8.0},
        "loss": 0.0,
        "router_cpu_pct": [3.0 * vehicles] * routers,
        "delivered_across_mesh": 5 if routers > 1 else 0,
        "rsu_uplink_bytes_per_s": [380000.0] * rsus,
    }


def fake_results(folder: Path) -> None:
    """The repository's recorded results, plus the new benchmarks' files in their shape."""
    shutil.copytree(RESULTS, folder)
    for name in ("tables", "comm_fps", "scale", "bench_run"):
        (folder / f"{name}.json").unlink(missing_ok=True)
    rows = [
        table_row("v-r18-decoupled", "v", "resnet18", "gkt", "decoupled", 1.0),
        table_row("vi-r18-vanilla", "vi", "resnet18", "gkt", "vanilla", 2.0),
        table_row("vi-r18-decoupled", "vi", "resnet18", "gkt", "decoupled", 3.0),
        table_row("vi-r50-decoupled", "vi", "resnet50", "gkt", "decoupled", 4.0),
        table_row("vi-r18-ipm", "vi", "resnet18", "ipm", "decoupled", 5.0),
        table_row("vi-r18-lss", "vi", "resnet18", "lss", "decoupled", 6.0),
    ]
    (folder / "tables.json").write_text(json.dumps(stamp("tables", {"threads": 2, "rows": rows})))
    comm = {
        "frames": 100,
        "drive_hz": 10,
        "speed": 0.3,
        "frame_interval_ms": 333.3,
        "pinning": {"rsu_and_router": [0], "vehicle": [1], "torch_threads": 1},
        "goal": {"async_ratio": 0.95, "met": False},
        "rows": [
            comm_row("ideal", "async", 0.97),
            comm_row("ideal", "sync", 0.7),
            comm_row("lte", "async", 0.9),
        ],
        "vehicle_only": {"fps_compute": 9.0, "fps_end_to_end": 8.9, "mAP": 30.0},
    }
    (folder / "comm_fps.json").write_text(json.dumps(stamp("comm_fps", comm)))
    scale = {
        "duration_s": 10,
        "rate_hz": 10.0,
        "message_bytes": 38000,
        "rows": [scale_row(1, s, v) for s in (1, 4) for v in (1, 4, 16)],
        "mesh": {"regions": ["a", "b"], "rows": [scale_row(2, 4, 16)]},
        "uplink_growth": {"1_rsus_1_to_16_vehicles": 1.0},
    }
    (folder / "scale.json").write_text(json.dumps(stamp("scale", scale)))


def test_every_section_and_plot_is_written(tmp_path: Path) -> None:
    fake_results(tmp_path / "results")
    out = write(tmp_path / "results", tmp_path / "docs" / "BENCHMARKS.md", [n for n, _ in STEPS])
    text = out.read_text()
    for title in (
        "Table 2",
        "Table 3",
        "Table 4",
        "Communication-aware FPS",
        "Bandwidth against accuracy",
        "Scale on one machine",
        "Across a city",
        "GPU",
    ):
        assert f"# {title}" in text, title
    assert "Not measured yet" not in text and "Not timed yet" in text
    # the paper's figures beside ours, and the goal judged from the rows
    assert "38.9" in text and "11621 MB" in text and "**3.0**" in text.replace("**4.0**", "")
    assert "NOT met (lowest 0.9 on lte)" in text
    assert "commit abc1234" in text and "Test CPU" in text
    images = re.findall(r"!\[[^]]*\]\(([^)]+)\)", text)
    assert len(images) >= 7
    for image in images:
        png = out.parent / image
        assert png.is_file() and png.read_bytes()[:4] == b"\x89PNG", image


def test_a_missing_result_names_its_command(tmp_path: Path) -> None:
    (tmp_path / "results").mkdir()
    text = write(tmp_path / "results", tmp_path / "BENCHMARKS.md", ["comm-fps"]).read_text()
    assert (
        "Not measured yet: `python -m benchmarks.bench_comm_fps` writes `benchmarks/results/comm_fps.json`"
        in text
    )
    assert "no GPU has been lent" in text
