"""Message signatures (ECDSA P-256, SHA-256), key ids, the trust store and `v2i keys generate`."""

from __future__ import annotations

import hashlib
import stat
import struct
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
import yaml
from cryptography.hazmat.primitives import serialization

from shared.cli import main
from shared.wire.signing import (
    DOMAIN,
    SIGNATURE_BYTES,
    Signer,
    generate_key,
    key_id,
    load_public_key,
    load_signer,
    public_pem,
    signed_bytes,
    verify,
)
from shared.wire.trust import (
    EXPIRED,
    NOT_YET_VALID,
    UNKNOWN_KEY,
    WRONG_REGION,
    WRONG_RSU,
    KeyEntry,
    RsuEntry,
    TrustStore,
    TrustStoreFile,
    load_trust_store,
    unix_us,
)

NOW = datetime(2026, 12, 23, tzinfo=UTC)


def test_signed_bytes_layout_is_the_documented_one() -> None:
    got = signed_bytes(2, "bev", b"HDR", b"payload")
    want = DOMAIN + bytes([2, 3]) + b"bev" + struct.pack(">I", 3) + b"HDR" + struct.pack(">I", 7) + b"payload"
    assert got == want
    # moving a byte from the header to the payload changes what is signed
    assert signed_bytes(2, "bev", b"HD", b"Rpayload") != got


def test_signature_is_64_bytes_and_verifies_only_unchanged() -> None:
    signer = Signer(generate_key())
    data = signed_bytes(2, "bev", b"header", b"\x00" * 1000)
    sig = signer.sign(data)
    public = signer.private_key.public_key()
    assert len(sig) == SIGNATURE_BYTES
    assert verify(public, data, sig)
    flipped = bytearray(data)
    flipped[-1] ^= 1
    assert not verify(public, bytes(flipped), sig)
    assert not verify(public, data, sig[:-1])  # wrong length
    assert not verify(public, data, bytes(64))  # r = s = 0
    assert not verify(generate_key().public_key(), data, sig)  # another key


def test_key_id_is_the_last_8_bytes_of_the_der_hash() -> None:
    public = generate_key().public_key()
    der = public.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    assert key_id(public) == hashlib.sha256(der).digest()[24:]
    assert len(key_id(public)) == 8


def test_public_key_pem_round_trip_and_bad_pem() -> None:
    public = generate_key().public_key()
    assert key_id(load_public_key(public_pem(public), "k")) == key_id(public)
    with pytest.raises(ValueError, match="^k: not a PEM public key$"):
        load_public_key("-----BEGIN PUBLIC KEY-----\nAAAA\n-----END PUBLIC KEY-----\n", "k")


def store_with(public_pem_text: str, regions: list[str]) -> TrustStore:
    entry = KeyEntry(
        public_key=public_pem_text, not_before=NOW, not_after=NOW + timedelta(days=30), regions=regions
    )
    return TrustStore.of(TrustStoreFile(rsus={"rsu0": RsuEntry(keys=[entry])}))


def test_trust_store_names_why_a_signer_is_refused() -> None:
    key = generate_key()
    kid = key_id(key.public_key())
    store = store_with(public_pem(key.public_key()), ["town"])
    inside = unix_us(NOW + timedelta(days=1))
    trusted, reason = store.check(kid, "rsu0", "town", inside)
    assert reason is None and trusted is not None and trusted.rsu_id == "rsu0"
    assert store.check(key_id(generate_key().public_key()), "rsu0", "town", inside) == (None, UNKNOWN_KEY)
    assert store.check(kid, "rsu1", "town", inside) == (None, WRONG_RSU)
    assert store.check(kid, "rsu0", "town", unix_us(NOW) - 1) == (None, NOT_YET_VALID)
    assert store.check(kid, "rsu0", "town", unix_us(NOW + timedelta(days=31))) == (None, EXPIRED)
    assert store.check(kid, "rsu0", "elsewhere", inside) == (None, WRONG_REGION)


def test_trust_store_file_errors_are_one_line(tmp_path) -> None:
    path = tmp_path / "trust.yaml"
    path.write_text(yaml.safe_dump({"rsus": {"rsu0": {"keys": [{"public_key": "x", "regions": ["a"]}]}}}))
    with pytest.raises(ValueError) as err:
        load_trust_store(path)
    assert str(err.value).startswith(f"{path}: rsus.rsu0.keys.0.not_before: ") and "\n" not in str(err.value)
    key = public_pem(generate_key().public_key())
    period = {"not_before": "2027-01-01T00:00:00Z", "not_after": "2026-01-01T00:00:00Z"}
    entry = {"public_key": key, "regions": ["a"], **period}
    path.write_text(yaml.safe_dump({"rsus": {"r": {"keys": [entry]}}}))
    with pytest.raises(ValueError, match="not_after must come after not_before"):
        load_trust_store(path)


def test_keys_generate_makes_a_private_key_and_a_loadable_store(tmp_path, capsys) -> None:
    out = tmp_path / "keys"
    assert main(["keys", "generate", "--rsu-id", "rsu0", "--out", str(out), "--regions", "town"]) == 0
    assert main(["keys", "generate", "--rsu-id", "rsu1", "--out", str(out)]) == 0
    signer = load_signer(out / "rsu0.key.pem")
    assert stat.S_IMODE((out / "rsu0.key.pem").stat().st_mode) == 0o600
    store = load_trust_store(out / "trust-store.yaml")
    assert {k.rsu_id for k in store.keys.values()} == {"rsu0", "rsu1"}
    now = unix_us(datetime.now(UTC))
    trusted, reason = store.check(signer.key_id, "rsu0", "town", now)
    assert reason is None
    data = signed_bytes(2, "heartbeat", b"h", b"")
    assert verify(trusted.public_key, data, signer.sign(data))
    assert signer.key_id.hex() in capsys.readouterr().out
    # a second key for the same RSU id is refused while the first one's file is there
    before = (out / "trust-store.yaml").read_text()
    assert main(["keys", "generate", "--rsu-id", "rsu0", "--out", str(out)]) == 2
    assert "a key is already there" in capsys.readouterr().err
    assert (out / "trust-store.yaml").read_text() == before


def test_the_documented_example_store_loads() -> None:
    path = Path(__file__).resolve().parents[1] / "deploy" / "trust-store.example.yaml"
    store = load_trust_store(path)
    assert [k.rsu_id for k in store.keys.values()] == ["rsu0"]
