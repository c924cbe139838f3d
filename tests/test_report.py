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
    (folder / "loader.json").write_text(json.dumps(stamp("loader", loader_result())))
    (folder / "onnx.json").write_text(json.dumps(stamp("onnx", onnx_result())))


def onnx_result() -> dict:
    """bench_onnx's file: the vehicle half short of its goal."""
    stages = {
        name: {"torch_ms": t, "onnxruntime_ms": o, "speedup": round(t / o, 3)}
        for name, t, o in (("rsu", 50.0, 45.0), ("vehicle", 60.0, 50.0), ("vehicle_frame", 53.0, 51.0))
    }
    return {
        "checkpoint": "checkpoints/tiny-vi.pt",
        "threads": 2,
        "frames": 20,
        "repeats": 3,
        "export_s": 40.0,
        "stages": stages,
        "goal": {"vehicle_speedup": 1.3, "met": False},
    }


def loader_result(measured: dict | None = None) -> dict:
    """bench_loader's file: two worker counts, one of them fast enough for the assumed GPU."""
    assumed = {"samples_per_s": 18.8, "step_s": 0.213, "rtx3090_samples_per_s": 6.3, "source": "assumed: X"}
    rows = [
        {"workers": w, "samples_per_s": r, "epoch_samples_per_s": r - 1, "first_batch_s": 2.0}
        for w, r in ((0, 2.5), (4, 20.5))
    ]
    ms = dict.fromkeys(("read_sample", "decode_jpeg", "rsu_targets", "encode", "to_tensor"), 10.0)
    ms.update(gt_targets=2.0, encode_rest=3.0, collate=40.0, total=111.0)
    demand = (measured or assumed)["samples_per_s"]
    return {
        "preset": "paper-r18",
        "front_image": [1080, 1920],
        "rsu_image": [1080, 1920],
        "data": {"path": "data/paper-loader", "train_samples": 64},
        "batch_size": 4,
        "mode": "vi-dropout",
        "passes": 3,
        "loader": "train.py's",
        "rows": rows,
        "stages": {"ms_per_sample": ms, "samples": 64, "images_per_sample": 3.5, "batch_mb": 497.7},
        "gpu": {"assumed": assumed, "measured": measured, "used": "measured" if measured else "assumed"},
        "fed": {
            "fed_by_workers": [r["workers"] for r in rows if r["samples_per_s"] >= demand],
            "cores_needed": round(demand * 0.111, 1),
        },
        "cores": 2,
        "load_average": {"before": 1.5, "after": 2.5},
    }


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
        "The training dataloader",
        "ONNX export on onnxruntime",
        "GPU",
    ):
        assert f"# {title}" in text, title
    assert "Not measured yet" not in text and "Not timed yet" in text
    # the paper's figures beside ours, and the goal judged from the rows
    assert "38.9" in text and "11621 MB" in text and "**3.0**" in text.replace("**4.0**", "")
    assert "NOT met (lowest 0.9 on lte)" in text
    assert "| vehicle | 60.0 | 50.0 | 1.20x |" in text and "faster on onnxruntime: **not met**" in text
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


def test_the_loader_section_judges_each_worker_count_against_the_gpu(tmp_path: Path) -> None:
    (tmp_path / "results").mkdir()
    path = tmp_path / "results" / "loader.json"
    path.write_text(json.dumps(stamp("loader", loader_result())))
    text = write(tmp_path / "results", tmp_path / "BENCHMARKS.md", ["loader"]).read_text()
    assert "`python -m benchmarks.bench_loader` · commit abc1234" in text
    assert "| 0 | 2.5 | 1.5 | 2.0 | NO |" in text and "| 4 | 20.5 | 19.5 | 2.0 | yes |" in text
    assert "GPU demand 18.8 samples/s" in text and "--device cuda` measures it" in text
    assert "Kept fed with 4 worker(s)" in text and "4 workers oversubscribe the 2 cores" in text
    assert "collate 40.0; 111.0 in all. 9% is decoding; 48% is making" in text
    assert "takes about 2.1 cores of loading alone" in text and "load average 1.5 before" in text
    measured = {"samples_per_s": 40.0, "step_s": 0.1, "device": "NVIDIA H100", "source": "measured: 20 steps"}
    path.write_text(json.dumps(stamp("loader", loader_result(measured))))
    text = write(tmp_path / "results", tmp_path / "BENCHMARKS.md", ["loader"]).read_text()
    assert "GPU demand 40.0 samples/s: NVIDIA H100" in text and "| 4 | 20.5 | 19.5 | 2.0 | NO |" in text
    assert "No worker count keeps it fed here: the best, 20.5 samples/s with 4 worker(s), is 51%" in text
