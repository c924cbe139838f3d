"""docs/BENCHMARKS.md and its plots, written from benchmarks/results/*.json alone: every figure
with the command, commit and machine it came from.

    python -m benchmarks.report [--results DIR] [--out docs/BENCHMARKS.md]

`make bench` (benchmarks/run.py) runs every benchmark and then this; `make bench-report` only
this. A section whose results file is missing says which command makes it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from benchmarks import plots
from benchmarks.common import RESULTS
from benchmarks.report_base import Report, provenance, table
from benchmarks.report_city import city_section
from benchmarks.report_system import part_sections, trust_sections

PAPER_TABLE2 = [  # V2I-HD rows of the paper's Table 2 (RTX 3090, 110 epochs of its V2I dataset)
    ("V", "R18", 24.5, 26.0, 27.2, 25.9, 44.5),
    ("V&I", "R18", 36.8, 39.6, 40.2, 38.9, 18.8),
    ("V", "R50", 28.4, 30.5, 32.8, 30.5, 20.8),
    ("V&I", "R50", 41.4, 45.5, 47.8, 44.9, 9.6),
]
MODALITY = {"v": "V", "vi": "V&I"}
UNTRAINED_MAP = 5.0  # below this best mAP, no tables row has learned the map yet
ATTENTION_COMMAND = "python -m benchmarks.bench_attention --device cpu --repeats 3"
PAPER_TABLE3 = [("vanilla", "R18", 28.1, 11621, 15.3), ("decoupled", "R18", 38.9, 8930, 18.8)]
PAPER_TABLE4 = [("IPM", 17.2, 15.4, 35.7), ("LSS", 19.6, 12.8, 39.2), ("GKT", 20.8, 15.2, 36.8)]


def rounded(ms: float | None) -> float | None:
    return None if ms is None else round(ms, 1)


def cores(ids: list[int]) -> str:
    return ", ".join(str(i) for i in ids)


def untrained(rows: list[dict]) -> list[str]:
    """A warning where no row has learned the map yet: its mAPs would rank noise."""
    best = max(x["mAP"] for x in rows)
    if best >= UNTRAINED_MAP:
        return []
    return [
        f"**No row has learned the map at this budget** (the best mAP is {best}): the mAP columns rank "
        "noise, not the variants. On a GPU, `preset: paper-r18` and a larger `steps` in "
        "recipes/paper-tables.yaml train the same rows to where they compare."
    ]


def paper_tables(r: Report) -> None:
    def table2(d: dict) -> list[str]:
        rows = [x for x in d["rows"] if x["view_transform"] == "gkt"]
        budget = d["rows"][0]["budget"]
        ours = [
            [
                MODALITY[x["mode"]],
                x["backbone"].replace("resnet", "R"),
                x["self_attn"],
                *(x["AP"][k] for k in plots.CLASSES),
                f"**{x['mAP']}**",
                x["fps"],
            ]
            for x in rows
        ]
        paper = [[m, b, "decoupled", c, dv, s, f"**{mp}**", f] for m, b, c, dv, s, mp, f in PAPER_TABLE2]
        head = ["modality", "backbone", "self-attention", "crossing", "divider", "stop line", "mAP", "FPS"]
        return [
            f"Every row trained from scratch by `v2i recipe recipes/paper-tables.yaml`, the same budget for "
            f"each: {budget['steps']} steps of batch {budget['batch']} on `{budget['data']}` (the tiny "
            f"preset: 256 x 144 images, 30 x 10 queries, 3 decoder layers), scored on its val split "
            f"({rows[0]['frames']} frames, 8 intersections no row trained on) by the network's top 50 pairs "
            f"(class probability; no fitted stages). FPS: the vehicle's frame at batch 1 on "
            f"{d['threads']} CPU threads (V&I with an RSU message). At this budget the rows are at the very "
            "start of training: they measure the variants' cost (FPS, parameters, memory), not the "
            "accuracy the paper reports.",
            *untrained(d["rows"]),
            table(head, ours),
            "The paper's V2I-HD rows (RTX 3090, 110 epochs, 1920 x 1080 images, 50 x 20 queries, 6 layers):",
            table(head, paper),
            r.figure(plots.tables_map, d, name="paper_tables"),
        ]

    def table3(d: dict) -> list[str]:
        rows = [
            x
            for x in d["rows"]
            if x["mode"] == "vi" and x["backbone"] == "resnet18" and x["view_transform"] == "gkt"
        ]
        ours = [[x["self_attn"], "R18", x["mAP"], f"{x['peak_rss_mb']:.0f} MB (RSS)", x["fps"]] for x in rows]
        paper = [[a, b, m, f"{mem} MB (GPU)", f] for a, b, m, mem, f in PAPER_TABLE3]
        head = ["self-attention", "backbone", "mAP", "peak training memory", "FPS"]
        att = r.load("attention")
        lines = [
            "Peak memory: the peak resident set of a fresh process training the row for 3 steps of batch 4 "
            "(model, optimizer state, data loading and activations; torch's peak allocation on a GPU).",
            table(head, ours),
            "The paper (R18):",
            table(head, paper),
        ]
        if att is not None:
            big = [
                x
                for x in att["ratios_decoupled_over_vanilla"]
                if x["scope"] == "block" and x["mode"] == "fwd+bwd"
            ]
            ratios = ", ".join(f"{x['size']}: time {x['time']}, memory {x['memory']}" for x in big)
            lines += [
                "One self-attention block alone, decoupled / vanilla, forward + backward "
                f"({provenance(att, ATTENTION_COMMAND)}): {ratios}.",
                r.figure(plots.attention, att, name="attention"),
            ]
        return lines

    def table4(d: dict) -> list[str]:
        rows = [
            x
            for x in d["rows"]
            if x["mode"] == "vi" and x["backbone"] == "resnet18" and x["self_attn"] == "decoupled"
        ]
        order = {"ipm": 0, "lss": 1, "gkt": 2}
        rows.sort(key=lambda x: order[x["view_transform"]])
        ours = [[x["view_transform"].upper(), x["mAP"], x["fps"], x["params_m"], x["rsu_fps"]] for x in rows]
        paper = [[v, m, f, p, None] for v, m, f, p in PAPER_TABLE4]
        head = ["BEV extractor", "mAP", "vehicle FPS", "params (M)", "RSU FPS (2 cameras)"]
        return [table(head, ours), "The paper (R18):", table(head, paper)]

    cmd = "v2i recipe recipes/paper-tables.yaml --out runs/paper-tables && python -m benchmarks.bench_tables"
    r.section("Table 2: vehicle-only against V&I, R18 and R50", "tables", cmd, table2)
    r.section("Table 3: vanilla against decoupled self-attention", "tables", cmd, table3)
    r.section("Table 4: the BEV extractors", "tables", cmd, table4)


def comm_section(r: Report) -> None:
    def body(d: dict) -> list[str]:
        head = [
            "link",
            "mode",
            "FPS compute",
            "FPS end to end",
            "ratio",
            "latency p50 / p99 ms",
            "link p50 ms",
            "wait p50 ms",
            "KB / msg",
            "used",
            "stale",
            "mAP",
        ]
        rows = []
        for x in d["rows"]:
            st = x["stages_ms"]
            rows.append(
                [
                    x["profile"],
                    x["mode"],
                    x["fps_compute"],
                    x["fps_end_to_end"],
                    x["ratio"],
                    f"{x['latency_ms']['p50']:.0f} / {x['latency_ms']['p99']:.0f}",
                    rounded(st.get("link", {}).get("p50")),
                    rounded(st.get("wait", {}).get("p50")),
                    round(x["bytes_per_message"] / 1e3, 1),
                    x["used"],
                    x["stale"],
                    x["mAP"],
                ]
            )
        vo = d["vehicle_only"]
        rows.append(
            [
                "(none)",
                "vehicle-only",
                vo["fps_compute"],
                vo.get("fps_end_to_end"),
                None,
                None,
                None,
                None,
                None,
                None,
                None,
                vo["mAP"],
            ]
        )
        met = d["goal"]["met"]
        worst = min((x for x in d["rows"] if x["mode"] == "async"), key=lambda x: x["ratio"], default=None)
        sync = [x["ratio"] for x in d["rows"] if x["mode"] == "sync"]
        goal = (
            f"Goal: async end-to-end / compute >= {d['goal']['async_ratio']} on every profile: "
            f"{'met' if met else 'NOT met'} (lowest {worst['ratio']} on {worst['profile']})"
            if worst
            else "No async rows."
        )
        if sync:
            goal += f"; sync mode costs the vehicle {100 * (1 - min(sync)):.0f}% at worst ({min(sync)})."
        stage_names = sorted({k for x in d["rows"] for k in x["stages_ms"]})
        return [
            "A router, one RSU and one V&I vehicle, real processes over Zenoh on loopback; the RSU (with "
            f"the router) pinned to core {cores(d['pinning']['rsu_and_router'])}, the vehicle to core "
            f"{cores(d['pinning']['vehicle'])}, one torch thread each. A {d['frames']}-frame "
            f"{d['drive_hz']} Hz "
            f"pass through an unseen intersection replayed at {d['speed']}x (a frame every "
            f"{d['frame_interval_ms']} ms, so that one core keeps up with the camera); each radio link "
            "emulated per 1398-byte fragment. "
            "Latency: the RSU's capture to the vehicle's map for fused frames. End-to-end FPS counts each "
            "frame from its camera (or the vehicle being free) to its map: waiting for and decoding RSU "
            "messages included.",
            goal,
            table(head, rows),
            f"Stages recorded per fused frame (p50 and p99 in comm_fps.json): {', '.join(stage_names)}.",
            r.figure(plots.comm_fps, d, name="comm_fps"),
        ]

    r.section("Communication-aware FPS", "comm_fps", "python -m benchmarks.bench_comm_fps", body)


def bandwidth_section(r: Report) -> None:
    def body(d: dict) -> list[str]:
        gap, drive, system = r.load("gap"), r.load("codec-drive"), r.load("system")
        vo = next(iter(gap["sets"].values()))["vehicle_only"]["baseline_mAP"] if gap else 0.0
        sets = [(d, vo)]
        if drive is not None and system is not None:
            sets.append((drive, system["vehicle_only"]["mAP"]))
        head = ["setting", "KB / message", "mAP", "encode ms", "decode ms"]
        tables = []
        for codec, vehicle_only in sets:
            rows = [
                [x["setting"], round(x["payload_bytes"] / 1e3, 1), x["mAP"], x["encode_ms"], x["decode_ms"]]
                for x in codec["rows"]
            ]
            tables += [
                f"{codec['data']} {codec['split']}, {codec['samples']} samples (vehicle-only {vehicle_only}; "
                f"commit {codec['commit']}):",
                table(head, rows),
            ]
        return [
            "Every RSU message through the wire codec, then the vehicle's default pipeline (the shipped "
            "tiny-vi.pt), against the vehicle-only file on the same frames; left the data/tiny val split, "
            "right the 16-frame drive of the running-system benchmark (`python -m benchmarks.bench_codec "
            "--drive --record codec-drive`), where sparsified messages lose up to 6 mAP.",
            r.figure(plots.bandwidth_map, sets, name="bandwidth_map"),
            *tables,
        ]

    r.section("Bandwidth against accuracy", "codec", "python -m benchmarks.bench_codec", body)


def scale_section(r: Report) -> None:
    def body(d: dict) -> list[str]:
        head = [
            "routers",
            "RSUs",
            "vehicles",
            "delivered / s",
            "latency p50 / p99 ms",
            "loss",
            "router CPU %",
            "uplink per RSU KB/s",
            "delivered across the mesh",
        ]
        rows = [
            [
                x["routers"],
                x["rsus"],
                x["vehicles"],
                x["delivered_per_s"],
                f"{x['latency_ms']['p50']} / {x['latency_ms']['p99']}",
                f"{100 * x['loss']:.1f}%",
                " / ".join(f"{c:.1f}" for c in x["router_cpu_pct"]),
                ", ".join(f"{b / 1e3:.0f}" for b in x["rsu_uplink_bytes_per_s"]),
                x.get("delivered_across_mesh"),
            ]
            for x in [*d["rows"], *d["mesh"]["rows"]]
        ]
        growth = ", ".join(
            f"{k.split('_')[0]} RSU(s), {k.split('_')[2]} to {k.split('_')[4]} vehicles: x{v}"
            for k, v in d.get("uplink_growth", {}).items()
        )
        lossy = [x for x in [*d["rows"], *d["mesh"]["rows"]] if x["loss"] > 0.01]
        worst = max(lossy, key=lambda x: x["loss"], default=None)
        limit = (
            f"Where messages were lost ({len(lossy)} cells; at most {100 * worst['loss']:.0f}%, with "
            f"{worst['rsus']} RSUs and {worst['vehicles']} vehicles), the vehicle processes, all on the "
            "same 2 cores as the RSUs, could not verify and decode every message in time, while the "
            f"router used {max(worst['router_cpu_pct']):.0f}% of a core: the limit there is this "
            "machine's cores, not the router."
            if worst
            else "No cell lost a message."
        )
        return [
            f"Replay mode: each RSU publishes a recording of the real RSU's messages "
            f"({d['message_bytes'] / 1e3:.1f} KB each), restamped and freshly signed, at "
            f"{d['rate_hz']:g} Hz; each vehicle verifies, gates and decodes every one as `v2i "
            f"vehicle` does, without running the network. {d['duration_s']:g} s per cell, every "
            "process on the same 2 cores. Latency: the message's send time to the vehicle's Zenoh "
            "callback. Mesh rows: two routers, one region each, half the vehicles on each router, "
            "every vehicle following region A for the first half of the cell and region B for the "
            "second, so half of them receive over the mesh in each half (router CPU per router).",
            f"Each RSU's uplink with the most vehicles over the fewest: {growth} (1.0: it does not grow). "
            "In the mesh, a region's RSUs send only while some vehicle follows their region (Zenoh drops a "
            "sample at the publisher when no subscriber matches), hence about half the uplink there.",
            limit,
            table(head, rows),
            r.figure(plots.scale, d, name="scale"),
            *city_section(d),
        ]

    r.section("Scale on one machine", "scale", "python -m benchmarks.bench_scale --rate-hz 10", body)


def other_sections(r: Report) -> None:
    def pipeline(d: dict) -> list[str]:
        head = ["#", "stage (tiny-vi, V&I)", "ms / frame", "mAP", *plots.CLASSES.values()]
        rows = [
            [i, s["name"], s["ms_per_frame"], s["mAP"], *s["classes"].values()]
            for i, s in enumerate(d["stages"])
        ]
        prof = [[k, v["fps_vi"], v["mAP_vi"], v["fps_v"], v["mAP_v"]] for k, v in d["profiles"].items()]
        t = d["timing"]
        return [
            f"The shipped tiny-vi.pt on {d['data']} val ({d['frames']} frames). The network runs once per "
            f"frame ({d['network_ms']['vi']} ms V&I, {d['network_ms']['v']} ms vehicle-only); each row adds "
            "one stage to the row above it on the same outputs (the rescorer replaces the line-evidence "
            "scores), so the last row but one is the full profile without the map memory and the last the "
            f"full profile. ms per frame: network + stages, the quickest of {t['rounds']} alternating rounds "
            f"over {t['frames']} frames, {t['threads']} threads, batch {t['batch']}; a single stage's cost "
            "is good to a few ms on this noisy VM. The `default` profile (every command's) runs the "
            "rescorer, both refiners on each frame's best 12 elements, unsure divider points following "
            "their sure neighbours and the placement scorer; `full` runs every stage on every element and "
            "the map memory (a streaming result: the paper scores single frames).",
            table(head, rows),
            table(["profile", "V&I FPS", "V&I mAP", "vehicle-only FPS", "vehicle-only mAP"], prof),
            r.figure(plots.pipeline_stages, d, name="pipeline"),
        ]

    def gap(d: dict) -> list[str]:
        s = next(iter(d["sets"].values()))
        return [
            f"V&I {s['link_down']['vi_mAP']}, link down {s['link_down']['baseline_mAP']}, vehicle-only "
            f"{s['vehicle_only']['baseline_mAP']} (the shipped files, {d['profile']} profile, data/tiny "
            "val).",
            r.figure(plots.gap_by_distance, d, name="gap"),
        ]

    def fps(d: dict) -> list[str]:
        head = ["network", "view", "precision", "vehicle V&I FPS", "vehicle-only FPS", "RSU (2 cameras) FPS"]
        rows = [
            [
                x["model"],
                x["view_transform"],
                x["precision"],
                x["vehicle_vi"]["fps"],
                x["vehicle_only"]["fps"],
                x["rsu_2cams"]["fps"],
            ]
            for x in d["rows"]
        ]
        return [
            "Batch 1, 2 threads, channels-last, synthetic inputs; the vehicle's frame is everything after "
            "the camera image (its backbone and view transform, the RSU message's decode and fusion, the "
            "map decoder and the default profile). A preset is timed untrained (no fitted stages). bf16 "
            "runs emulated on a CPU without AVX-512 BF16 or AMX, hence far slower than fp32 here.",
            table(head, rows),
        ]

    r.section("The stages after the network", "pipeline", "python -m benchmarks.bench_pipeline", pipeline)
    r.section("Where the RSU helps", "gap", "python -m benchmarks.bench_gap --data data/tiny", gap)
    r.section(
        "Vehicle and RSU compute",
        "fps",
        "python -m benchmarks.bench_fps --device cpu --precisions fp32 bf16",
        fps,
    )


def gpu_section(r: Report) -> None:
    d = r.load("fps_gpu")
    r.parts.append("## GPU")
    if d is None:
        r.parts.append(
            "Not measured: no GPU has been lent to this project's sessions yet. `make bench-gpu` is ready: "
            "it records the paper-r18 and tiny FPS (`fps_gpu.json`) and the attention comparison "
            "(`attention_gpu.json`). The paper's figures to set them against: V&I R18 18.8 FPS on an RTX "
            "3090, and decoupled against vanilla self-attention 8,930 against 11,621 MB of training memory."
        )
        return
    r.parts.append(provenance(d, "make bench-gpu"))
    r.parts.append(
        table(
            ["network", "precision", "vehicle V&I FPS", "paper"],
            [[x["model"], x["precision"], x["vehicle_vi"]["fps"], "18.8 (RTX 3090)"] for x in d["rows"]],
        )
    )


def run_time(r: Report, step_names: list[str]) -> str:
    """What the full run takes: each step's last timed run, and the steps not timed yet."""
    d = r.load("bench_run") or {"steps": {}}
    steps = dict(d["steps"])
    tables = r.load("tables")
    trained = [x.get("train_s") for x in tables["rows"]] if tables else []
    if "tables-train" not in steps and trained and None not in trained:
        # the recipe's training, as its checkpoints record it (dataset generation not included)
        steps["tables-train"] = {"seconds": sum(trained), "commit": tables["commit"], "date": tables["date"]}
        steps["tables-train"]["note"] = "the checkpoints' own training times"
    total = sum(s["seconds"] for s in steps.values())
    rows = [
        [f"{name} ({s['note']})" if "note" in s else name, f"{s['seconds'] / 60:.1f}", s["commit"], s["date"]]
        for name, s in steps.items()
    ]
    untimed = [n for n in step_names if n not in steps]
    lines = [
        f"`make bench` runs {len(step_names)} steps and then writes this page. The steps timed so far "
        f"took {total / 60:.0f} min on the machine named in their sections (each step's last run):",
        table(["step", "minutes", "commit", "date"], rows),
    ]
    if untimed:
        lines.append(
            f"Not timed yet (their results predate the timed runner): {', '.join(untimed)}; together "
            "about an hour on 2 cores when last run, so the full run is about "
            f"{total / 3600 + 1:.1f} h."
        )
    return "\n\n".join(lines)


def write(results: Path, out: Path, step_names: list[str]) -> Path:
    r = Report(results, out)
    paper_tables(r)
    comm_section(r)
    bandwidth_section(r)
    scale_section(r)
    other_sections(r)
    trust_sections(r)
    part_sections(r)
    gpu_section(r)
    head = [
        "# Benchmarks",
        "Every figure on this page comes from `make bench` (benchmarks/run.py: each benchmark writes "
        "`benchmarks/results/NAME.json`, then benchmarks/report.py writes this page and the plots in "
        "`docs/benchmarks/` from those files; `make bench-report` only rewrites the page). Each section "
        "names its command, the commit it was measured at (a clean tree) and the machine.",
        run_time(r, step_names),
    ]
    out.write_text("\n\n".join([*head, *r.parts]) + "\n")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "BENCHMARKS.md"
    )
    args = parser.parse_args()
    from benchmarks.run import STEPS  # the runner imports this module: its steps only now

    print(f"wrote {write(args.results, args.out, [name for name, _ in STEPS])}")


if __name__ == "__main__":
    main()
