"""The report's sections on the running system's parts: the signed message path, hostile input,
attacks and faults, the ground tile, what the cameras see, the generator, the training
dataloader and the system on shared cores (benchmarks/report.py places them)."""

from __future__ import annotations

from benchmarks.report_base import Report, table

ATTACKS = [  # (what the attacker sent, as trust.json names it, what the vehicle rejects it as)
    ("random bytes", "not_msgpack"),
    ("unsigned copy, later seq", "unsigned"),
    ("signed by the attacker's key", "unknown_key"),
    ("real signature, changed header", "bad_signature"),
    ("dated an hour ahead", "unsigned (its time is never read)"),
    ("the real message again (replay)", "replay"),
    ("made-up RSU", "unknown_key, its meta too"),
]


def yes(flag: bool) -> str:
    return "yes" if flag else "NO"


def share(ms: dict, *stages: str) -> int:
    """The stages' percentage of a sample's total."""
    return round(100 * sum(ms[k] for k in stages) / ms["total"])


def loader_demand(d: dict) -> str:
    """What the GPU consumes (measured or assumed, and where from) and which workers keep up."""
    gpu = d["gpu"][d["gpu"]["used"]]
    demand = gpu["samples_per_s"]
    if d["gpu"]["used"] == "assumed":
        line = (
            f"GPU demand {demand} samples/s, a step of {gpu['step_s']} s ({gpu['source']}); "
            "`python -m benchmarks.bench_loader --device cuda` measures it where a GPU is lent."
        )
    else:
        line = (
            f"GPU demand {demand} samples/s: {gpu['device']}, a step of {gpu['step_s']} s ({gpu['source']})."
        )
    fed = d["fed"]["fed_by_workers"]
    if fed:
        line += f" Kept fed with {', '.join(map(str, fed))} worker(s)."
    else:
        best = max(d["rows"], key=lambda x: x["samples_per_s"])
        line += (
            f" No worker count keeps it fed here: the best, {best['samples_per_s']} samples/s with "
            f"{best['workers']} worker(s), is {100 * best['samples_per_s'] / demand:.0f}% of the demand."
        )
    line += (
        f" At 0 workers' {d['stages']['ms_per_sample']['total']} ms of a core a sample, that demand takes "
        f"about {d['fed']['cores_needed']} cores of loading alone."
    )
    over = [str(x["workers"]) for x in d["rows"] if x["workers"] > d["cores"]]
    if over:
        line += f" {', '.join(over)} workers oversubscribe the {d['cores']} cores."
    load = d["load_average"]
    return line + f" 1-minute load average {load['before']} before the run, {load['after']} after."


def loader(d: dict) -> list[str]:
    """bench_loader: samples/s per worker count, against the GPU's demand, and where the time goes."""
    demand = d["gpu"][d["gpu"]["used"]]["samples_per_s"]
    rows = [
        [
            x["workers"],
            x["samples_per_s"],
            x["epoch_samples_per_s"],
            x["first_batch_s"],
            yes(x["samples_per_s"] >= demand),
        ]
        for x in d["rows"]
    ]
    ms, stages = d["stages"]["ms_per_sample"], d["stages"]
    h, w = d["front_image"]
    return [
        f"`v2i train`'s data path for {d['preset']} ({w} x {h} front and RSU images, {d['mode']} with "
        f"augmentation, batch {d['batch_size']}; {d['loader']}) on {d['data']['train_samples']} train "
        f"samples, {d['passes']} epochs a row. samples/s: after each epoch's first round of batches "
        "(one per worker); epoch samples/s: with the workers' start-up, which train.py pays every epoch.",
        table(["workers", "samples/s", "epoch samples/s", "first batch s", "keeps the GPU fed"], rows),
        loader_demand(d),
        f"Where the time goes with 0 workers, ms a sample ({stages['images_per_sample']} images, "
        f"{stages['batch_mb']} MB a batch): reading the sample {ms['read_sample']}, JPEG decoding "
        f"{ms['decode_jpeg']}, RSU targets {ms['rsu_targets']}, encoding {ms['encode']} (images to "
        f"uint8 RGB tensors {ms['to_tensor']}, GT targets {ms['gt_targets']}, the zero-padded RSU "
        f"slots and the rest {ms['encode_rest']}), collate {ms['collate']}; {ms['total']} in all. "
        f"{share(ms, 'decode_jpeg')}% is decoding; {share(ms, 'to_tensor', 'encode_rest', 'collate')}% "
        "is making, padding and copying the image tensors at full size (uint8; the GPU normalizes them).",
    ]


def onnx(d: dict) -> list[str]:
    """bench_onnx: each half on onnxruntime against PyTorch, side by side."""
    rows = [
        [stage, x["torch_ms"], x["onnxruntime_ms"], f"{x['speedup']:.2f}x"]
        for stage, x in d["stages"].items()
    ]
    goal = d["goal"]
    verdict = "met" if goal["met"] else "not met"
    return [
        f"`v2i export {d['checkpoint']}` ({d['export_s']} s), then each stage of {d['frames']} val frames "
        f"on both runtimes in turn, batch 1, {d['threads']} threads each (median ms):",
        table(["stage", "PyTorch ms", "onnxruntime ms", "speedup"], rows),
        f"Goal: the vehicle half at least {goal['vehicle_speedup']}x faster on onnxruntime: **{verdict}**. "
        "PyTorch already runs every convolution channels-last through oneDNN, and decompresses only the "
        "window of the RSU grid the ego grid reads (the graph decompresses all of it); onnxruntime's gain "
        "is the rest of the graph's overhead. vehicle_frame adds the default profile's stages: the heads' "
        "cores on onnxruntime, their sampling and placement in PyTorch either way.",
    ]


def trust_sections(r: Report) -> None:
    def signing(d: dict) -> list[str]:
        bev = next(x for x in d["rows"] if x["type"] == "bev")
        rows = [
            [name, round(x["bytes"] / 1e3, 1), x["rsu_ms"], x["vehicle_ms"], x["total_ms"]]
            for name, x in d["message_path"].items()
        ]
        return [
            "ECDSA P-256 over SHA-256 (`cryptography`), one thread, medians: a "
            f"{bev['payload_bytes'] / 1e3:.1f} "
            f"KB BEV message signs in {bev['sign_ms']:.2f} ms and verifies in {bev['verify_ms']:.2f} ms. "
            f"The whole path of a BEV message, on the system drive's real RSU messages (goal {d['goal_ms']} "
            "ms: not met by the default codec, whose zstd level 6 is most of the RSU's share):",
            table(
                [
                    "codec",
                    "KB",
                    "RSU: codec, header, sign, serialize ms",
                    "vehicle: parse, verify, decode ms",
                    "total ms",
                ],
                rows,
            ),
        ]

    def fuzz(d: dict) -> list[str]:
        total = d["total"]
        return [
            f"{d['inputs_per_target']:,} seeded mutations of real messages per target ({len(d['targets'])} "
            f"targets: the four message types, the vehicle's feeds and gate, every tensor codec setting): "
            f"{total['inputs']:,} inputs, {total['crashes']} crashes (anything but a named rejection, or an "
            f"input over {d['slow_s']} s), {total['seconds']} s."
        ]

    def trust(d: dict) -> list[str]:
        flood, faults = d["flood"], d["faults"]
        rejected = flood["rejected"]
        attacks = [[sent, flood["sent"].get(sent), reason] for sent, reason in ATTACKS]
        med = flood["median"]
        links = faults["links"]
        alone = links[0]["vehicle_only_mAP"]
        link_rows = [
            [
                "blackout 5 s" if x["blackout"] else f"{100 * x['loss']:.0f}% fragment loss",
                x["frames"][0],
                x["fused"],
                x["mAP"],
                alone,
            ]
            for x in links
        ]
        rsu, router, kill = faults["rsu_restart"], faults["router_restart"], faults["vehicle_kill"]
        return [
            "Real router, RSU and vehicle processes on loopback, signed as `v2i launch` signs. Attacks: a "
            f"second Zenoh session puts {flood['rate_hz_per_key']:.0f} messages a second on the real RSU's "
            "key, cycling through these, and as many of a made-up RSU with its own token and meta:",
            table(["attack", "sent", "rejected as"], attacks),
            f"Rejections counted by the vehicle: {', '.join(f'{k} {v}' for k, v in rejected.items())}. "
            f"Under that flood: the same fused frames as without it, {yes(flood['same_fused_frames'])}; the "
            f"same map, {yes(flood['same_map'])} (mAP {flood['mAP']['clean']}); the vehicle's FPS was "
            f"{flood['fps_compute_ratio']} (compute) and {flood['fps_end_to_end_ratio']} (end to end) of a "
            "control drive with the same flood in another region, medians of "
            f"{flood['rounds']} rounds ({med['flood']['fps_compute']:.2f} against "
            f"{med['clean']['fps_compute']:.2f} FPS); goal 0.95, not met on this noisy VM.",
            "Faults (an 8 s drive at 5 Hz replayed at 0.4x; async, staleness 600 ms):",
            table(
                ["fault", "measured", "goal"],
                [
                    [
                        "RSU SIGKILLed, the same command started again",
                        f"{rsu['frames']} frames; vehicle-only in the {rsu['fallback_frames']} frames "
                        "between; fused "
                        f"again {rsu['refused_s']} s after its first message",
                        "<= 1 s",
                    ],
                    [
                        "router SIGKILLed, back 2 s later",
                        f"both reconnected by themselves; fused again {router['refused_s']} s after it "
                        "listened",
                        "<= 2 s",
                    ],
                    [
                        "vehicle SIGKILLed",
                        f"`v2i report` rebuilt {kill['rebuilt_frames']} frames and a map of "
                        f"{kill['map_features']} elements from frames.jsonl",
                        "readable",
                    ],
                ],
            ),
            table(["link", "frames", "fused", "mAP", "vehicle-only mAP"], link_rows),
        ]

    r.section("A signed message's path", "signing", "python -m benchmarks.bench_signing", signing)
    r.section("Hostile input", "fuzz", "python -m benchmarks.bench_fuzz", fuzz)
    r.section("Attacks and faults", "trust", "python -m benchmarks.bench_trust", trust)


def part_sections(r: Report) -> None:
    def tile(d: dict) -> list[str]:
        return [
            f"The RSU's ground tile once a second: {d['tile_cells'][0]} x {d['tile_cells'][1]} cells of "
            f"{d['tile_m']} m, grey PNG, {d['bytes']['p50'] / 1e3:.1f} KB median "
            f"({d['bytes']['p99'] / 1e3:.1f} "
            f"KB p99; {d['mbps_at_1hz']} Mbps at 1 Hz); rendering {d['render_ms']['p50']} ms, PNG "
            f"{d['png_ms']['p50']} ms, decoding on the vehicle {d['decode_ms']['p50']} ms (medians over "
            f"{d['tiles']} tiles); an RSU camera sees {100 * d['seen']['p50']:.0f}% of its cells."
        ]

    def coverage(d: dict) -> list[str]:
        rows = [
            [k, f"{100 * c['ego']:.0f}%", f"{100 * c['rsu']:.0f}%", f"{100 * c['either']:.0f}%"]
            for k, c in d["classes"].items()
        ]
        return [
            f"Share of the GT map's cells in view, {d['samples']} {d['split']} samples of {d['data']}:",
            table(["class", "ego camera", "RSU cameras", "either"], rows),
        ]

    def generator(d: dict) -> list[str]:
        runs = ", ".join(f"{x['samples_per_s']} samples/s on {x['workers']} worker(s)" for x in d["runs"])
        return [f"{d['runs'][0]['samples']} {d['preset']} samples: {runs} (goal {d['goal_samples_per_s']})."]

    def fusion(d: dict) -> list[str]:
        ms = d["ms"]
        return [
            f"Decompressing only the window of the RSU grid the ego grid reads ({d['window_cells'][0]} x "
            f"{d['window_cells'][1]} of {d['rsu_cells'][0]} x {d['rsu_cells'][1]} cells): "
            f"{ms['decompressor_window']} ms against {ms['decompressor']} ms; warp {ms['warp']} ms, fusion "
            f"{ms['fusion']} ms ({ms['fusion_vehicle_only']} vehicle-only), `decode_map` "
            f"{ms['decode_map_vi']} ms "
            f"against {ms['decode_map_vehicle_only']} ms vehicle-only."
        ]

    def system(d: dict) -> list[str]:
        rows = [
            [
                x["profile"],
                x["codec"],
                round(x["bytes_per_message"] / 1e3, 1),
                x["fps_compute"],
                x["fps_end_to_end"],
                f"{x['latency_p50_ms']:.0f} / {x['latency_p99_ms']:.0f}",
                x["link_p50_ms"],
                f"{x['used']} / {x['frames']}",
                x["mAP"],
            ]
            for x in d["rows"]
        ]
        return [
            f"A router, an RSU and a V&I vehicle sharing the 2 cores (sync, a {d['frames']}-frame drive; "
            f"vehicle-only {d['vehicle_only']['mAP']}): what the testbed costs, where the "
            "communication-aware "
            "FPS section gives each side its own core. It also checks each link's measured delay against "
            "its physical limit (system.json).",
            table(
                [
                    "link",
                    "codec",
                    "KB / msg",
                    "FPS compute",
                    "FPS end to end",
                    "latency p50 / p99 ms",
                    "link p50 ms",
                    "RSU frames used",
                    "mAP",
                ],
                rows,
            ),
        ]

    r.section("The running system on shared cores", "system", "python -m benchmarks.bench_system", system)
    r.section(
        "What an RSU message costs the vehicle",
        "fusion-cost",
        "python -m benchmarks.bench_fusion_cost",
        fusion,
    )
    r.section("The ground tile", "tile", "python -m benchmarks.bench_tile", tile)
    r.section("What the cameras see", "coverage", "python -m benchmarks.bench_coverage", coverage)
    r.section("The synthetic generator", "generator_tiny", "python -m benchmarks.bench_generator", generator)
    r.section("The training dataloader", "loader", "python -m benchmarks.bench_loader", loader)
    r.section("ONNX export on onnxruntime", "onnx", "python -m benchmarks.bench_onnx", onnx)
