"""The vehicle's run report: frames, FPS, latency by stage, bandwidth, RSU message fate, accuracy.

fps.compute counts only the vehicle's own work (front camera -> BEV -> fusion -> map);
fps.end_to_end is communication-aware: frames / the time they took including waiting for
and decoding RSU messages (the rate a back-to-back replay would reach). A frame's time starts
when its camera fired or, if the vehicle was still busy with the frame before, when it was
free: behind_ms says how long the camera images waited, so that a replay faster than the
vehicle shows as such instead of as a slow link.
"""

from __future__ import annotations

import numpy as np

from shared.metrics.score import format_table


def percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50": 0.0, "p99": 0.0, "mean": 0.0}
    arr = np.asarray(values, dtype=float)
    return {
        "p50": round(float(np.percentile(arr, 50)), 3),
        "p99": round(float(np.percentile(arr, 99)), 3),
        "mean": round(float(arr.mean()), 3),
    }


def frame_times(camera_us: int, free_us: int, done_us: int) -> tuple[float, float]:
    """(frame_ms, behind_ms) of a frame whose camera fired at ``camera_us``, on a vehicle free
    of the frame before at ``free_us``, done at ``done_us``: the frame starts at the later of the
    two, so that a queue of camera images counts as behind, not as the frame's own time."""
    begin = max(camera_us, free_us)
    return (done_us - begin) / 1e3, (begin - camera_us) / 1e3


def build_report(
    frames: list[dict], rsu_messages: dict, message_bytes: list[int], duration_s: float, accuracy: dict
) -> dict:
    """frames: per-frame measurements; rsu_messages: {received, used, stale, rejected: {reason: n}}
    counted per message; message_bytes: the size of every message that arrived."""
    n = len(frames)
    used = sum(f["used_rsu"] for f in frames)
    stage_names = sorted({k for f in frames for k in f.get("stages", {})})
    return {
        "frames": n,
        "fps": {
            "compute": round(n / max(sum(f["compute_ms"] for f in frames) / 1e3, 1e-9), 2),
            "end_to_end": round(n / max(sum(f["frame_ms"] for f in frames) / 1e3, 1e-9), 2),
        },
        "latency_ms": {
            **percentiles([f["e2e_ms"] for f in frames]),
            "stages": {
                k: percentiles([f["stages"][k] for f in frames if k in f.get("stages", {})])
                for k in stage_names
            },
        },
        "bandwidth": {
            "bytes_per_message": round(float(np.mean(message_bytes)), 1) if message_bytes else 0.0,
            "mbps": round(sum(message_bytes) * 8 / max(duration_s, 1e-9) / 1e6, 4),
        },
        "rsu_messages": rsu_messages,
        "feature_age_ms": percentiles([f["feature_age_ms"] for f in frames if "feature_age_ms" in f]),
        "behind_ms": percentiles([f["behind_ms"] for f in frames if "behind_ms" in f]),
        # the link stage of the fused messages taken apart: what the radio model asked for, the
        # real Zenoh hop, and the hold between them (shared/transport/link_arrival.py)
        "link_emulation": {
            "frames": sum("link_emulation" in f for f in frames),
            **{
                k: percentiles([f["link_emulation"][k] for f in frames if "link_emulation" in f])
                for k in ("model_ms", "transport_ms", "hold_ms")
            },
        },
        "frames_with_rsu": used,
        "duration_s": round(duration_s, 2),
        "accuracy": accuracy,
    }


def rsu_warning(report: dict) -> str | None:
    """A V&I run that fused no RSU message at all says why, where the numbers alone would not:
    its map is then vehicle-only."""
    msgs = report["rsu_messages"]
    if not report.get("use_rsu") or msgs["used"] > 0:
        return None
    if msgs["received"] == 0:
        return "no RSU message arrived (is an RSU of this region up and connected to the router?)"
    rejected = sum(msgs["rejected"].values())
    return (
        f"none of the {msgs['received']} RSU messages that arrived was fused ({msgs['stale']} not "
        f"matched: too late, superseded or the ego outside the RSU's grid; {rejected} rejected): the map "
        "is vehicle-only; if they came late (feature age): RSU and vehicle started by hand need the same "
        "--start-wall-us, and a slow machine a lower --speed"
    )


def format_report(report: dict) -> str:
    lat, bw, msgs = report["latency_ms"], report["bandwidth"], report["rsu_messages"]
    lines = [
        f"frames {report['frames']}  (with RSU features: {report['frames_with_rsu']})"
        + (f"  skipped {report['frame_errors']} unreadable" if report.get("frame_errors") else ""),
        f"FPS  compute {report['fps']['compute']:.2f}   end-to-end {report['fps']['end_to_end']:.2f}",
        f"latency ms  p50 {lat['p50']:.1f}   p99 {lat['p99']:.1f}",
    ]
    for name, s in lat["stages"].items():
        lines.append(f"   {name:<14} p50 {s['p50']:8.2f}   p99 {s['p99']:8.2f}")
    lines += [
        f"bandwidth  {bw['bytes_per_message']:.0f} B/message   {bw['mbps']:.3f} Mbps",
        message_line(msgs),
        f"feature age ms  p50 {report['feature_age_ms']['p50']:.1f}   "
        f"p99 {report['feature_age_ms']['p99']:.1f}",
        *link_emulation_lines(report.get("link_emulation")),
        *tile_lines(report.get("tiles")),
        format_table(report["accuracy"]),
    ]
    if report.get("warning"):
        lines.append(f"warning: {report['warning']}")
    return "\n".join(lines)


def message_line(msgs: dict) -> str:
    if "received" not in msgs:  # a report rebuilt from frames.jsonl: the counts died with the process
        return f"RSU messages  used {msgs['used']}  (received, stale and rejected: not in frames.jsonl)"
    return (
        f"RSU messages  received {msgs['received']}  used {msgs['used']}  stale {msgs['stale']}  "
        f"rejected {sum(msgs['rejected'].values())} {msgs['rejected'] or ''}"
    )


def tile_lines(tiles: dict | None) -> list[str]:
    """The RSU ground tiles, when the vehicle's refiner reads them."""
    if tiles is None:
        return []
    rejected, kb = tiles["rejected"], tiles["bytes"] / 1e3
    return [
        f"ground tiles  received {tiles['received']} ({kb:.0f} KB)  read in {tiles['used']} frames  "
        f"rejected {sum(rejected.values())} {rejected or ''}"
    ]


def link_emulation_lines(emulation: dict | None) -> list[str]:
    """The link stage taken apart, when the messages carried emulated-link stamps."""
    if not emulation or not emulation.get("frames"):
        return []
    counts = ", ".join(
        f"{k} {emulation[k]}"
        for k in ("held", "overdue", "ignored_stamps", "release_errors")
        if emulation.get(k)
    )
    return [
        f"link emulation ms  model p50 {emulation['model_ms']['p50']:.2f}   real hop p50 "
        f"{emulation['transport_ms']['p50']:.2f}   held p50 {emulation['hold_ms']['p50']:.2f}   ({counts})"
    ]
