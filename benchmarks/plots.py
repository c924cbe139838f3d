"""The benchmark report's figures, one function per plot, each drawn from one results JSON and
saved as a PNG (benchmarks/report.py places them in docs/BENCHMARKS.md)."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")  # files only: no display on a benchmark machine
import matplotlib.pyplot as plt  # noqa: E402

CLASSES = {"ped_crossing": "crossing", "divider": "divider", "stop_line": "stop line"}


def save(fig: plt.Figure, path: Path, source: dict) -> Path:
    """Every figure names the machine and commit its numbers came from."""
    machine = source.get("machine", {})
    fig.text(
        0.99,
        0.005,
        f"{machine.get('cpu', '?')}, {machine.get('cores', '?')} cores; commit {source.get('commit')}",
        ha="right",
        va="bottom",
        fontsize=7,
        color="grey",
    )
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def tables_map(tables: dict, path: Path) -> Path:
    """Per-class AP and mAP of every paper-tables row, grouped by row."""
    rows = tables["rows"]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    width = 0.2
    for i, (key, label) in enumerate([*CLASSES.items(), ("mAP", "mAP")]):
        values = [r["mAP"] if key == "mAP" else r["AP"][key] for r in rows]
        ax.bar([x + (i - 1.5) * width for x in range(len(rows))], values, width, label=label)
    ax.set_xticks(range(len(rows)), [r["row"] for r in rows], rotation=15, fontsize=8)
    ax.set_ylabel("AP (%)")
    budget = rows[0]["budget"]
    ax.set_title(f"Paper tables' rows, {budget['steps']} steps of batch {budget['batch']} each", fontsize=10)
    ax.legend(fontsize=8)
    return save(fig, path, tables)


def comm_fps(comm: dict, path: Path) -> Path:
    """End-to-end / compute FPS per link profile, async and sync, with the goal; latency p50/p99."""
    rows = comm["rows"]
    profiles = list(dict.fromkeys(r["profile"] for r in rows))
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
    for i, mode in enumerate(["async", "sync"]):
        by = {r["profile"]: r for r in rows if r["mode"] == mode}
        xs = [p + (i - 0.5) * 0.38 for p in range(len(profiles))]
        left.bar(xs, [by[p]["ratio"] if p in by else 0 for p in profiles], 0.38, label=mode)
        right.bar(
            xs, [by[p]["latency_ms"]["p50"] if p in by else 0 for p in profiles], 0.38, label=f"{mode} p50"
        )
        right.scatter(
            xs,
            [by[p]["latency_ms"]["p99"] if p in by else 0 for p in profiles],
            marker="_",
            s=200,
            color="black",
            zorder=3,
            label="p99" if i else None,
        )
    left.axhline(comm["goal"]["async_ratio"], color="red", lw=1, ls="--", label="goal (async)")
    left.set_ylabel("end-to-end FPS / compute FPS")
    left.set_ylim(0, 1.1)
    right.set_ylabel("capture -> map latency (ms)")
    for ax in (left, right):
        ax.set_xticks(range(len(profiles)), profiles, rotation=25, fontsize=8)
        ax.legend(fontsize=7)
    left.set_title(f"{comm['frames']} frames, RSU and vehicle on a core each", fontsize=10)
    return save(fig, path, comm)


def bandwidth_map(sets: list[tuple[dict, float]], path: Path) -> Path:
    """Bytes per message (log) against mAP over the codec settings, one panel per (codec results,
    vehicle-only mAP on the same frames), with the vehicle-only level and the 40 KB budget."""
    fig, axes = plt.subplots(1, len(sets), figsize=(5.5 * len(sets), 4.2), squeeze=False)
    for ax, (codec, vehicle_only) in zip(axes[0], sets, strict=True):
        for i, r in enumerate(sorted(codec["rows"], key=lambda r: r["payload_bytes"])):
            kb, default = r["payload_bytes"] / 1e3, r["setting"].startswith("default")
            ax.scatter(kb, r["mAP"], color="tab:red" if default else "tab:blue", zorder=3)
            label = r["setting"].replace("default: ", "default ")
            ax.annotate(
                label,
                (kb, r["mAP"]),
                fontsize=6.5,
                rotation=60,
                xytext=(0, 6 + 10 * (i % 2)),
                textcoords="offset points",
                ha="left",
                va="bottom",
            )
        ax.axhline(vehicle_only, color="grey", ls="--", lw=1, label=f"vehicle-only ({vehicle_only:.1f})")
        ax.axvline(40, color="green", ls=":", lw=1, label="40 KB budget")
        ax.set_xscale("log")
        ticks = [10, 20, 40, 100, 200, 500]
        ax.set_xticks(ticks, [str(t) for t in ticks])
        ax.minorticks_off()
        top = max(r["mAP"] for r in codec["rows"])
        ax.set_ylim(min(vehicle_only, *(r["mAP"] for r in codec["rows"])) - 3, top + 10)
        ax.set_xlabel("KB per message (log)")
        ax.set_ylabel("mAP (%)")
        ax.set_title(f"{codec['data']} {codec['split']} ({codec['samples']} samples)", fontsize=10)
        ax.legend(fontsize=8, loc="lower right")
    return save(fig, path, sets[0][0])


def pipeline_stages(pipeline: dict, path: Path) -> Path:
    """ms per frame against mAP as each stage after the network is added."""
    stages = pipeline["stages"]
    fig, ax = plt.subplots(figsize=(7, 4))
    xs, ys = [s["ms_per_frame"] for s in stages], [s["mAP"] for s in stages]
    ax.plot(xs, ys, marker="o")
    for i in range(len(stages)):
        ax.annotate(str(i), (xs[i], ys[i]), fontsize=7, xytext=(3, -9), textcoords="offset points")
    ax.set_xlabel("ms per frame (network + stages, 2 threads)")
    ax.set_ylabel("mAP (%)")
    ax.set_title("Each stage after the network (numbers: rows of the table)", fontsize=10)
    return save(fig, path, pipeline)


def gap_by_distance(gap: dict, path: Path) -> Path:
    """mAP by the ego car's distance to the intersection: V&I, link down, vehicle-only."""
    bins = next(iter(gap["sets"].values()))["by_intersection_distance"]
    fig, ax = plt.subplots(figsize=(7, 3.6))
    width = 0.27
    for i, (key, label) in enumerate(
        [("vi", "V&I"), ("link_down", "link down"), ("vehicle_only", "vehicle-only")]
    ):
        ax.bar(
            [x + (i - 1) * width for x in range(len(bins))],
            [b[key] for b in bins.values()],
            width,
            label=label,
        )
    ax.set_xticks(range(len(bins)), [f"{k}\n{b['frames']} frames" for k, b in bins.items()], fontsize=8)
    ax.set_ylabel("mAP (%)")
    ax.set_title(f"Where the RSU helps ({gap['profile']} profile)", fontsize=10)
    ax.legend(fontsize=8)
    return save(fig, path, gap)


def attention(att: dict, path: Path) -> Path:
    """Forward + backward time and peak memory of one self-attention block against query count."""
    cells = [c for c in att["cells"] if c["scope"] == "block" and c["mode"] == "fwd+bwd"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.4))
    for kind in ("vanilla", "decoupled"):
        mine = sorted((c for c in cells if c["kind"] == kind), key=lambda c: c["queries"])
        q = [c["queries"] for c in mine]
        left.plot(q, [c["median_ms"] for c in mine], marker="o", label=kind)
        right.plot(q, [c["peak_mb"] for c in mine], marker="o", label=kind)
    queries = sorted({c["queries"] for c in cells})
    for ax, label in ((left, "ms (forward + backward)"), (right, "peak MB")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(queries, [str(q) for q in queries])
        ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.minorticks_off()
        ax.set_xlabel("queries (instances x points)")
        ax.set_ylabel(label)
        ax.legend(fontsize=8)
    return save(fig, path, att)


def scale(sc: dict, path: Path) -> Path:
    """Delivered messages per second and each RSU's uplink against the number of vehicles."""
    rows = sc["rows"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.4))
    for rsus in sorted({r["rsus"] for r in rows}):
        mine = sorted((r for r in rows if r["rsus"] == rsus), key=lambda r: r["vehicles"])
        v = [r["vehicles"] for r in mine]
        left.plot(v, [r["delivered_per_s"] for r in mine], marker="o", label=f"{rsus} RSU(s)")
        uplink = [max(r["rsu_uplink_bytes_per_s"]) / 1e3 for r in mine]
        right.plot(v, uplink, marker="o", label=f"{rsus} RSU(s), busiest RSU")
    left.set_ylabel("messages delivered / s (all vehicles)")
    right.set_ylabel("RSU uplink (KB/s)")
    right.set_ylim(0, 1.5 * max(max(r["rsu_uplink_bytes_per_s"]) for r in rows) / 1e3)
    counts = sorted({r["vehicles"] for r in rows})
    for ax in (left, right):
        ax.set_xscale("log")
        ax.set_xticks(counts, [str(c) for c in counts])
        ax.minorticks_off()
        ax.set_xlabel("vehicles")
        ax.legend(fontsize=8, loc="upper left")
    return save(fig, path, sc)
