"""The report's section on paper: how a deployment grows across a city, its numbers worked out from
the scale benchmark's measurements (benchmarks/results/scale.json)."""

from __future__ import annotations

RADIO_MBPS = {"dsrc-6mbps": 6.0, "cv2x": 20.0, "lte": 10.0}


def router_cost(d: dict) -> tuple[float, dict]:
    """Core-seconds a router spends per delivered message, from the single-router cell that
    delivered the most (where fixed costs matter least); and that cell."""
    busiest = max((r for r in d["rows"] if r["routers"] == 1), key=lambda r: r["delivered_per_s"])
    cpu = sum(busiest["router_cpu_pct"])
    return cpu / 100 / max(busiest["delivered_per_s"], 1e-9), busiest


def city_section(d: dict) -> list[str]:
    cost, cell = router_cost(d)
    per_core = 1 / cost if cost > 0 else float("inf")
    rate, size = d["rate_hz"], d["message_bytes"]
    uplink_mbps = size * 8 * rate / 1e6
    rsus_per_core = {k: per_core / (rate * k) for k in (1, 4, 16)}
    radio = ", ".join(f"{name} {mbps / uplink_mbps:.1f}" for name, mbps in RADIO_MBPS.items())
    return [
        "### Across a city (on paper)",
        "- **One router mesh per region.** Each district of intersections gets its own Zenoh router (or a "
        "pair, for failover); its RSUs connect to it and publish under `v2i/<region>/<rsu_id>/...`. The "
        "district routers mesh with their neighbours, so a key published in one region reaches a "
        "subscriber on any router, as the mesh row above measures, while traffic nobody asks for stays "
        "where it was published (Zenoh drops a sample at the publisher when no subscriber matches).",
        "- **What a vehicle subscribes to.** A vehicle connects to the router of the region it is in and "
        "subscribes to the BEV and tile keys of the region it is in and the region it is driving into, "
        "dropping the one behind it at the boundary; it follows the RSUs' liveliness tokens and asks each "
        "new RSU for its signed meta before fusing its messages (docs/PROTOCOL.md). Per-RSU keys let it "
        "narrow that to the RSUs within range of its route.",
        f"- **How many RSUs a router serves.** The busiest single-router cell here ({cell['rsus']} RSUs, "
        f"{cell['vehicles']} vehicles) delivered {cell['delivered_per_s']:.0f} messages/s at "
        f"{sum(cell['router_cpu_pct']):.0f}% of one core: about {cost * 1e6:.0f} us of router CPU per "
        f"delivered message, so one core delivers about {per_core:,.0f} messages/s. At {rate:g} Hz per "
        f"RSU that is about {rsus_per_core[1]:,.0f} RSUs with one vehicle listening to each, "
        f"{rsus_per_core[4]:,.0f} with 4 and {rsus_per_core[16]:,.0f} with 16 (a router process uses "
        "several cores; these figures are from a 2-core VM that also ran every RSU and vehicle).",
        f"- **Uplink.** Each RSU sends each message once, to its router, whatever the number of vehicles "
        f"(the uplink column above): {size / 1e3:.1f} KB x {rate:g} Hz = {uplink_mbps:.1f} Mbps per RSU, "
        "to be carried by the pole's wired or cellular backhaul.",
        f"- **Where the limit is.** Not the router: the vehicle's radio. A vehicle in range of k RSUs "
        f"receives k x {uplink_mbps:.1f} Mbps; the RSUs a link carries at that rate: {radio}. A DSRC "
        "channel at 6 Mbps is full with two RSUs in range, and lossy at its edge (the communication-aware "
        "FPS section: messages that lose a fragment are lost whole); the vehicle's own compute (its FPS "
        "above) is the next limit, not the network.",
    ]
