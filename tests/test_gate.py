"""The vehicle's gate and its meta book: every acceptance rule, each rejection by its name."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta

import msgpack

from shared.geometry import BevGrid, Pose
from shared.transport.bridge import Received
from shared.wire import MetaHeader, PoseSpec, decode_message, encode_message
from shared.wire.signing import COORDINATE_BYTES, Signer, generate_key, public_pem
from shared.wire.trust import Acceptance, KeyEntry, RsuEntry, TrustStore, TrustStoreFile
from tests.test_rsu_feed import GRID, message
from vehicle_client.gate import FROM_FUTURE, NO_META, REPLAY, TOO_OLD, WRONG_MODEL, Gate
from vehicle_client.rsu_meta import OK, MetaBook

NOW = 1_800_000_000_000_000  # the vehicle's clock in these tests (2027)
KEY = "v2i/demo/rsu-a/bev"
P256_ORDER = 0xFFFFFFFF00000000FFFFFFFFFFFFFFFFBCE6FAADA7179E84F3B9CAC2FC632551  # n of the curve


def store_of(signer: Signer) -> TrustStore:
    now = datetime.now(UTC)
    entry = KeyEntry(
        public_key=public_pem(signer.private_key.public_key()),
        not_before=now - timedelta(days=3650),
        not_after=now + timedelta(days=3650),
        regions=["demo"],
    )
    return TrustStore.of(TrustStoreFile(rsus={"rsu-a": RsuEntry(keys=[entry])}), "test store")


def signed(seq: int, capture_us: int, signer: Signer) -> bytes:
    """tests.test_rsu_feed.message, signed by ``signer``."""
    msg = decode_message(message(seq, capture_us))
    return encode_message("bev", msg.header, msg.payload, signer=signer)


def arrival(data: bytes, recv_us: int = NOW) -> Received:
    return Received(key=KEY, payload=data, attachment=None, recv_us=recv_us)


def gate_for(signer: Signer, states: dict[str, str] | None = None) -> Gate:
    states = {"rsu-a": OK} if states is None else states
    return Gate(Acceptance(store_of(signer), "demo"), states.get)


def test_a_message_outside_the_acceptance_window_is_refused_before_its_signature() -> None:
    rsu = Signer(generate_key())
    gate = gate_for(rsu)
    assert gate.reason(arrival(signed(0, NOW - 1_000_000, rsu)), "bev") is None
    assert gate.reason(arrival(signed(1, NOW + 39_000, rsu)), "bev") is None  # a clock a little fast
    assert gate.reason(arrival(signed(2, NOW + 41_000, rsu)), "bev") == FROM_FUTURE
    assert gate.reason(arrival(signed(3, NOW + 3_600_000_000, rsu)), "bev") == FROM_FUTURE
    assert gate.reason(arrival(signed(4, NOW - 2_001_000, rsu)), "bev") == TOO_OLD
    assert gate.reason(arrival(signed(5, 0, rsu)), "bev") == TOO_OLD  # 1970 is a time too
    wide = Gate(Acceptance(store_of(rsu), "demo"), {"rsu-a": OK}.get, future_ms=100, max_age_ms=5000)
    assert wide.reason(arrival(signed(2, NOW + 41_000, rsu)), "bev") is None
    assert wide.reason(arrival(signed(4, NOW - 2_001_000, rsu)), "bev") is None


def test_nothing_of_an_rsu_without_a_verified_meta_for_this_model_gets_in() -> None:
    rsu = Signer(generate_key())
    data = signed(0, NOW, rsu)
    assert gate_for(rsu, {}).reason(arrival(data), "bev") == NO_META
    assert gate_for(rsu, {"rsu-a": WRONG_MODEL}).reason(arrival(data), "bev") == WRONG_MODEL
    assert gate_for(rsu).reason(arrival(data), "bev") is None


def test_replays_are_refused_by_identity_a_restarted_rsu_is_not() -> None:
    rsu = Signer(generate_key())
    gate = gate_for(rsu)
    first = signed(5, NOW - 100_000, rsu)
    assert gate.reason(arrival(first), "bev") is None
    assert gate.reason(arrival(first, NOW + 50_000), "bev") == REPLAY  # the same bytes again
    # the same frame signed again (ECDSA signatures differ each time): the same identity
    assert gate.reason(arrival(signed(5, NOW - 100_000, rsu)), "bev") == REPLAY
    # the same signed bytes with the other valid signature (r, n - s), which verifies too
    env = msgpack.unpackb(first, raw=False)
    sig = env["auth"]["sig"]
    s = int.from_bytes(sig[COORDINATE_BYTES:], "big")
    env["auth"]["sig"] = sig[:COORDINATE_BYTES] + (P256_ORDER - s).to_bytes(COORDINATE_BYTES, "big")
    malleated = msgpack.packb(env, use_bin_type=True)
    assert gate_for(rsu).reason(arrival(malleated), "bev") is None  # it verifies: only the cache stops it
    assert gate.reason(arrival(malleated), "bev") == REPLAY
    # a restarted RSU counts seq from 0 again, with new capture times: not a replay
    assert gate.reason(arrival(signed(0, NOW, rsu)), "bev") is None
    assert gate.reason(arrival(signed(5, NOW - 50_000, rsu)), "bev") is None


def test_of_two_copies_checked_at_once_one_gets_in() -> None:
    """Zenoh may run a subscriber's callback on several threads: both copies pass the replay
    check before either's signature is verified, and only one may be let in."""
    rsu = Signer(generate_key())
    real, both_verifying = Acceptance(store_of(rsu), "demo"), threading.Barrier(2)

    class AtOnce:
        def signer(self, env: object) -> tuple:
            return real.signer(env)  # type: ignore[arg-type]

        def permits(self, key: object, msg: object, now_us: int) -> str | None:
            both_verifying.wait(timeout=5)
            return real.permits(key, msg, now_us)  # type: ignore[arg-type]

    gate = Gate(AtOnce(), {"rsu-a": OK}.get)  # type: ignore[arg-type]
    data = signed(0, NOW, rsu)
    with ThreadPoolExecutor(2) as pool:
        outcomes = list(pool.map(lambda _: gate.reason(arrival(data), "bev"), range(2)))
    assert sorted(map(str, outcomes)) == ["None", REPLAY]


def test_a_rejected_message_is_not_remembered_so_the_real_one_still_gets_in() -> None:
    rsu, attacker = Signer(generate_key()), Signer(generate_key())
    gate = gate_for(rsu)
    assert gate.reason(arrival(signed(7, NOW, attacker)), "bev") == "unknown_key"
    assert gate.reason(arrival(signed(7, NOW, rsu)), "bev") is None


def test_the_signature_is_verified_before_the_header_is_read() -> None:
    rsu = Signer(generate_key())
    gate = gate_for(rsu)
    assert gate.reason(arrival(b"\xc1"), "bev") == "not_msgpack"
    # a header that would not validate: never parsed, as nothing signed it
    env = msgpack.unpackb(message(0, NOW), raw=False)
    env["header"] = msgpack.packb({"rsu_id": "rsu-a", "seq": -1})
    assert gate.reason(arrival(msgpack.packb(env, use_bin_type=True)), "bev") == "unsigned"
    # signed, then read: published on another RSU's key, or of another kind
    data = signed(0, NOW, rsu)
    assert gate.reason(Received("v2i/demo/rsu-b/bev", data, None, NOW), "bev") == "bad_header"
    assert gate.reason(arrival(data), "tile") == "bad_type"


def meta(
    signer: Signer | None, model_id: str = "sha256:ab", rsu_id: str = "rsu-a", region: str = "demo"
) -> bytes:
    header = MetaHeader(
        rsu_id=rsu_id,
        region=region,
        grid=GRID,
        world_from_grid=PoseSpec.of(Pose.identity()),
        cameras=[],
        model_id=model_id,
        codec=decode_message(message(0, NOW)).header.codec,
        rate_hz=10.0,
    )
    return encode_message("meta", header, signer=signer)


def test_a_meta_is_verified_for_its_rsu_region_model_and_grid() -> None:
    rsu, attacker = Signer(generate_key()), Signer(generate_key())
    acceptance = Acceptance(store_of(rsu), "demo")
    book = MetaBook(None, "demo", acceptance, "sha256:ab", GRID)  # type: ignore[arg-type]
    assert book.judge(meta(rsu), "rsu-a") == OK and "rsu-a" in book.metas
    assert book.judge(meta(rsu, model_id="sha256:cd"), "rsu-a") == WRONG_MODEL
    assert book.judge(meta(attacker), "rsu-a") == "unknown_key"
    assert book.judge(meta(None), "rsu-a") == "unsigned"
    assert book.judge(meta(rsu, rsu_id="rsu-b"), "rsu-a") == "bad_header"
    assert book.judge(meta(rsu, region="elsewhere"), "rsu-a") == "bad_header"
    other_grid = GRID.of(BevGrid(4.0, 4.0, 4.0, 4.0, 2.0))
    book.grid = other_grid
    assert book.judge(meta(rsu), "rsu-a") == WRONG_MODEL
    assert book.rejected == {WRONG_MODEL: 2, "unknown_key": 1, "unsigned": 1, "bad_header": 2}
    assert book.fusable({"rsu-a", "rsu-b"}) == set()  # judging alone admits nothing: follow() does


def test_a_departed_rsu_keeps_its_meta_for_its_last_messages_and_is_verified_again_on_return() -> None:
    acceptance = Acceptance(store_of(Signer(generate_key())), "demo")
    book = MetaBook(None, "demo", acceptance, "sha256:ab", GRID)  # type: ignore[arg-type]
    book.states = {"rsu-a": OK, "rsu-b": OK}
    book.forget_the_gone({"rsu-b"}, now=100.0)  # rsu-a's token left
    assert book.state("rsu-a") == OK and book.fusable({"rsu-b"}) == {"rsu-b"}  # in flight, not fused
    book.forget_the_gone({"rsu-b"}, now=101.9)
    assert book.state("rsu-a") == OK
    book.forget_the_gone({"rsu-b"}, now=102.1)  # past the grace: gone
    assert book.state("rsu-a") is None
    book.forget_the_gone(set(), now=200.0)  # rsu-b left ...
    book.forget_the_gone({"rsu-b"}, now=200.5)  # ... and came back (restarted): verified afresh
    assert book.state("rsu-b") is None
