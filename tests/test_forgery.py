"""Forged RSU messages over real processes: the attacker of benchmarks/attacks.py, a second Zenoh
session on the router, puts on the real RSU's key random bytes and copies of each real message
unsigned, signed by its own key, with the signature broken, dated an hour ahead and verbatim
(a replay); it answers meta queries for the real RSU with a meta of its own, and runs a made-up
RSU (its own liveliness token, meta and messages). The vehicle rejects every one by its reason
and fuses only the real RSU's."""

from __future__ import annotations

from pathlib import Path

from benchmarks.attacks import Attacker
from shared.data.loader import V2IDataset
from shared.launch import RsuSpec, Scenario, VehicleSpec, launch, rsu_ids
from tests.test_system import CHECKPOINT, SEQUENCE, frames, free_port, unseen  # noqa: F401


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
    real_rsu = rsu_ids(V2IDataset(unseen), [SEQUENCE])[SEQUENCE]
    with Attacker(f"tcp/127.0.0.1:{port}", real_rsu, str(CHECKPOINT), rate_hz=20) as attacker:
        summary = launch(scenario, tmp_path)
    assert summary["exit_codes"] == [0, 0], (tmp_path / "vehicle0.log").read_text()[-2000:]
    (vi,) = summary["vehicles"]
    assert summary["signed"] and vi["signed"] and min(attacker.sent.values()) >= 3, attacker.sent
    rejected = vi["rsu_messages"]["rejected"]
    # the copy dated an hour ahead is unsigned: refused as such before its time is read
    for reason in ("not_msgpack", "unsigned", "unknown_key", "bad_signature", "replay"):
        assert rejected.get(reason, 0) >= 1, (reason, rejected)
    # the made-up RSU's messages and metas are signed by a key no trust store holds (unknown_key);
    # an RSU with a trusted key but no verified meta would be refused as no_meta (tests/test_gate.py)
    assert vi["rsu_meta"]["verified"] == [real_rsu], vi["rsu_meta"]
    assert vi["rsu_meta"]["rejected"].get("unknown_key", 0) >= 1, vi["rsu_meta"]  # the attacker's metas
    fused = [f["rsu"] for f in frames(tmp_path / "vehicle0" / "frames.jsonl") if f["rsu"] is not None]
    assert fused, "the real RSU's messages still get through"
    assert all(r["seq"] < 1000 and r["rsu_id"] == real_rsu for r in fused), "no forged frame was fused"
