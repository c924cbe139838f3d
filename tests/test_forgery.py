"""Forged RSU messages over real processes: a second Zenoh session on the router republishes
each real BEV message unsigned, signed by a key no trust store holds, and with its signature
broken; the vehicle rejects every one by its reason and fuses only the real RSU's."""

from __future__ import annotations

import hashlib
import queue
import threading
from pathlib import Path

import msgpack

from shared.launch import RsuSpec, Scenario, VehicleSpec, launch
from shared.transport import region_wildcard
from shared.wire import decode_message, encode_message
from shared.wire.signing import Signer, generate_key
from tests.test_system import CHECKPOINT, SEQUENCE, client_of, frames, free_port, unseen  # noqa: F401


def forgeries(real: bytes, attacker: Signer) -> list[bytes]:
    """Three forgeries of one real message, each a later frame than it: unsigned, signed by the
    attacker's own key, and the real signature over changed bytes."""
    msg = decode_message(real)
    later = msg.header.model_copy(update={"seq": msg.header.seq + 1000})
    unsigned = encode_message("bev", later, msg.payload)
    foreign = encode_message("bev", later, msg.payload, signer=attacker)
    env = msgpack.unpackb(real, raw=False)
    env["header"] = msgpack.packb({**msgpack.unpackb(env["header"], raw=False), "seq": msg.header.seq + 2000})
    return [unsigned, foreign, msgpack.packb(env, use_bin_type=True)]


def attack(endpoint: str, stop: threading.Event, sent: list[int]) -> None:
    """Until ``stop``: every real BEV message heard on the region is answered by its forgeries."""
    attacker, heard, ours = Signer(generate_key()), queue.Queue(), set()
    with client_of(endpoint) as session:
        sub = session.declare_subscriber(
            region_wildcard("demo", "bev"), lambda s: heard.put((str(s.key_expr), s.payload.to_bytes()))
        )
        while not stop.is_set():
            try:
                key, data = heard.get(timeout=0.1)
            except queue.Empty:
                continue
            if hashlib.sha256(data).digest() in ours:
                continue
            for forged in forgeries(data, attacker):
                ours.add(hashlib.sha256(forged).digest())
                session.put(key, forged)
                sent[0] += 1
        sub.undeclare()


def test_forged_messages_are_rejected_by_reason_and_never_fused(unseen: Path, tmp_path: Path) -> None:  # noqa: F811
    port = free_port()
    scenario = Scenario(
        name="forgery",
        data=unseen,
        checkpoint=CHECKPOINT,
        port=port,
        start_delay_s=20,
        timeout_s=120,
        rsus=[RsuSpec(sequence=SEQUENCE, link="5g")],
        vehicles=[VehicleSpec(sequence=SEQUENCE, sync="async", staleness_ms=600)],
    )
    stop, sent = threading.Event(), [0]
    thread = threading.Thread(target=attack, args=(f"tcp/127.0.0.1:{port}", stop, sent), daemon=True)
    thread.start()
    try:
        summary = launch(scenario, tmp_path)
    finally:
        stop.set()
        thread.join(timeout=30)
    assert summary["exit_codes"] == [0, 0], (tmp_path / "vehicle0.log").read_text()[-2000:]
    (vi,) = summary["vehicles"]
    assert summary["signed"] and vi["signed"] and sent[0] >= 3
    rejected = vi["rsu_messages"]["rejected"]
    assert rejected.get("unsigned", 0) >= 1 and rejected.get("unknown_key", 0) >= 1, rejected
    assert rejected.get("bad_signature", 0) >= 1, rejected
    fused = [f["rsu"] for f in frames(tmp_path / "vehicle0" / "frames.jsonl") if f["rsu"] is not None]
    assert fused, "the real RSU's messages still get through"
    assert all(r["seq"] < 1000 for r in fused), "no forged frame was fused"
