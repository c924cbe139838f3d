"""The vehicle's trust store: which RSU may sign with which key, when, and where.

A YAML or JSON file (documented in deploy/trust-store.example.yaml) maps each RSU id to its
public keys; each key has a validity period and the regions the RSU may publish in with it, the
part a 1609.2 certificate's validity, region and permissions play. ``TrustStore.check`` says why
a signed message's signer is not acceptable, by a named reason; the signature itself is checked
by ``shared.wire.signing.verify``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path

import yaml
from cryptography.hazmat.primitives.asymmetric import ec
from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.io import read_yaml_mapping, validation_message, write_text_atomic
from shared.wire.messages import Decoded, Envelope
from shared.wire.signing import generate_key, key_id, load_public_key, private_pem, public_pem, verify

# the reasons ``check`` gives, as the vehicle's report counts them
UNKNOWN_KEY, WRONG_RSU, NOT_YET_VALID, EXPIRED, WRONG_REGION = (
    "unknown_key",
    "wrong_rsu",
    "key_not_yet_valid",
    "key_expired",
    "region_not_allowed",
)


class KeyEntry(BaseModel):
    model_config = ConfigDict(extra="forbid")
    public_key: str = Field(description="PEM SubjectPublicKeyInfo of a P-256 key")
    not_before: AwareDatetime
    not_after: AwareDatetime
    regions: list[str] = Field(min_length=1, description="the regions the RSU may publish in with this key")

    @model_validator(mode="after")
    def _period(self) -> KeyEntry:
        if self.not_after <= self.not_before:
            raise ValueError("not_after must come after not_before")
        return self


class RsuEntry(BaseModel):
    model_config = ConfigDict(extra="forbid")
    keys: list[KeyEntry] = Field(min_length=1)


class TrustStoreFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    rsus: dict[str, RsuEntry] = Field(default_factory=dict)


@dataclass(frozen=True)
class TrustedKey:
    rsu_id: str
    public_key: ec.EllipticCurvePublicKey
    not_before_us: int  # Unix microseconds, as the messages' capture times
    not_after_us: int
    regions: frozenset[str]


def unix_us(moment: datetime) -> int:
    return int(round(moment.timestamp() * 1e6))


class TrustStore:
    """The trusted keys by their 8-byte ``key_id``."""

    def __init__(self, keys: list[TrustedKey]) -> None:
        self.keys: dict[bytes, TrustedKey] = {}
        for k in keys:
            kid = key_id(k.public_key)
            if kid in self.keys:
                first = self.keys[kid].rsu_id
                raise ValueError(f"key {kid.hex()} is listed twice (RSUs {first} and {k.rsu_id})")
            self.keys[kid] = k

    @staticmethod
    def of(spec: TrustStoreFile, what: str = "trust store") -> TrustStore:
        keys = []
        for rsu_id, entry in spec.rsus.items():
            for i, k in enumerate(entry.keys):
                public = load_public_key(k.public_key, f"{what}: rsus.{rsu_id}.keys.{i}.public_key")
                period = unix_us(k.not_before), unix_us(k.not_after)
                keys.append(TrustedKey(rsu_id, public, *period, frozenset(k.regions)))
        return TrustStore(keys)

    def check(self, kid: bytes, rsu_id: str, region: str, at_us: int) -> tuple[TrustedKey | None, str | None]:
        """The key a message names, the RSU and region it claims and its capture time -> (the
        trusted key, None) when that key may sign for that RSU there and then, else (None, the
        reason)."""
        key = self.keys.get(kid)
        if key is None:
            return None, UNKNOWN_KEY
        if key.rsu_id != rsu_id:
            return None, WRONG_RSU
        if at_us < key.not_before_us:
            return None, NOT_YET_VALID
        if at_us > key.not_after_us:
            return None, EXPIRED
        if region not in key.regions:
            return None, WRONG_REGION
        return key, None


def read_trust_store_file(path: Path) -> TrustStoreFile:
    """The file's entries, validated; ValueError with one line naming the file and field."""
    try:
        return TrustStoreFile.model_validate(read_yaml_mapping(path, "a trust store"))
    except ValidationError as exc:
        raise ValueError(validation_message(exc, str(path))) from None


def load_trust_store(path: Path) -> TrustStore:
    """A trust-store file -> the TrustStore; ValueError with one line naming the file and field."""
    return TrustStore.of(read_trust_store_file(path), str(path))


def add_key(path: Path, rsu_id: str, entry: KeyEntry) -> None:
    """Add one key to the RSU's entry in the trust-store file at ``path`` (made if missing),
    written atomically, so that a failed write leaves the old file whole."""
    spec = read_trust_store_file(path) if path.exists() else TrustStoreFile()
    if rsu_id in spec.rsus:
        spec.rsus[rsu_id].keys.append(entry)
    else:
        spec.rsus[rsu_id] = RsuEntry(keys=[entry])
    TrustStore.of(spec, str(path))  # refuses a key listed twice before anything is written
    write_text_atomic(path, yaml.safe_dump(spec.model_dump(mode="json"), sort_keys=False))


UNSIGNED, BAD_SIGNATURE = "unsigned", "bad_signature"


@dataclass(frozen=True)
class Acceptance:
    """Which messages a receiver in ``region`` takes: signed by a key that ``store`` trusts, with a
    signature that verifies over the bytes as received (``signer``, before the header is read),
    for the RSU the header names, at the message's time (``permits``). ``store`` None: every
    message (an unsigned testbed run, --allow-unsigned)."""

    store: TrustStore | None
    region: str

    def signer(self, env: Envelope | Decoded) -> tuple[TrustedKey | None, str | None]:
        """(the trusted key whose signature ``env`` carries, None), or (None, why not): unsigned,
        unknown_key, bad_signature. Reads nothing of the header. (None, None) without a store."""
        if self.store is None:
            return None, None
        if env.auth.key_id is None or env.auth.sig is None:
            return None, UNSIGNED
        key = self.store.keys.get(env.auth.key_id)
        if key is None:
            return None, UNKNOWN_KEY
        if not verify(key.public_key, env.signed(), env.auth.sig):
            return None, BAD_SIGNATURE
        return key, None

    def permits(self, key: TrustedKey | None, msg: Decoded, now_us: int) -> str | None:
        """None when ``key`` (``signer``'s) may sign ``msg``: for the RSU its header names, at its
        time (a meta has none: ``now_us``), in this region; else wrong_rsu, key_not_yet_valid,
        key_expired or region_not_allowed."""
        if self.store is None or key is None:
            return None
        header = msg.header
        times = (getattr(header, name, None) for name in ("capture_ts_us", "ts_us"))
        at_us = next((t for t in times if t is not None), now_us)  # 0 is a time too
        return self.store.check(msg.auth.key_id, header.rsu_id, self.region, at_us)[1]  # type: ignore[arg-type]

    def reason(self, msg: Decoded, now_us: int) -> str | None:
        """None when ``msg`` is accepted, else why not (a rejection reason the report counts)."""
        key, why = self.signer(msg)
        return why if why is not None else self.permits(key, msg, now_us)


def generate_rsu_key(
    rsu_id: str, key_file: Path, store: Path, regions: list[str], valid_days: float
) -> bytes:
    """A new P-256 key for ``rsu_id``: its public half added to the trust store ``store`` (valid
    from now for ``valid_days`` in ``regions``), then the private key written to ``key_file``,
    readable by its owner only. Refuses (ValueError) to replace a key file. Returns the key id."""
    if key_file.exists():
        raise ValueError(f"{key_file}: a key is already there (remove it to make a new one)")
    if valid_days <= 0:
        raise ValueError(f"the validity period must be > 0 days, got {valid_days}")
    key = generate_key()
    now = datetime.now(UTC).replace(microsecond=0)
    entry = KeyEntry(
        public_key=public_pem(key.public_key()),
        not_before=now,
        not_after=now + timedelta(days=valid_days),
        regions=regions,
    )
    add_key(store, rsu_id, entry)
    key_file.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(private_pem(key))
    return key_id(key.public_key())
