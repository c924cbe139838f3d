"""Message signatures: ECDSA over NIST P-256 with SHA-256, as IEEE 1609.2 signs V2X messages.

What is signed is ``signed_bytes``: the protocol version, the message type, the header bytes
and the payload, each length-prefixed so that no two messages give the same bytes. The
signature travels as 64 bytes, r then s, each 32 bytes big-endian (fixed length, unlike DER).
A key is named by its ``key_id``: the last 8 bytes of the SHA-256 of the public key's DER
SubjectPublicKeyInfo, as 1609.2's HashedId8 names a certificate. The math is the
``cryptography`` library's (OpenSSL).
"""

from __future__ import annotations

import hashlib
import struct
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.utils import decode_dss_signature, encode_dss_signature

DOMAIN = b"v2i-hd/sig/1\x00"  # what every signed byte string starts with
SIGNATURE_BYTES = 64
KEY_ID_BYTES = 8
COORDINATE_BYTES = 32


def signed_bytes(version: int, kind: str, header: bytes, payload: bytes) -> bytes:
    """The exact bytes a signature covers: DOMAIN, the version (u8), the type's length (u8) and
    ASCII, the header's length (u32, big-endian) and bytes, the payload's length (u32) and bytes."""
    name = kind.encode("ascii")
    return b"".join(
        [
            DOMAIN,
            struct.pack(">BB", version, len(name)),
            name,
            struct.pack(">I", len(header)),
            header,
            struct.pack(">I", len(payload)),
            payload,
        ]
    )


def key_id(public_key: ec.EllipticCurvePublicKey) -> bytes:
    """The key's 8-byte id: the last 8 bytes of SHA-256 over its DER SubjectPublicKeyInfo."""
    der = public_key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    return hashlib.sha256(der).digest()[-KEY_ID_BYTES:]


def generate_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


class Signer:
    """Signs messages with one private key; ``key_id`` names its public half."""

    def __init__(self, private_key: ec.EllipticCurvePrivateKey) -> None:
        if not isinstance(private_key.curve, ec.SECP256R1):
            raise ValueError(f"the signing key must be on P-256, not {private_key.curve.name}")
        self.private_key = private_key
        self.key_id = key_id(private_key.public_key())

    def sign(self, data: bytes) -> bytes:
        """``data`` (``signed_bytes``) -> the 64-byte signature r || s."""
        r, s = decode_dss_signature(self.private_key.sign(data, ec.ECDSA(hashes.SHA256())))
        return r.to_bytes(COORDINATE_BYTES, "big") + s.to_bytes(COORDINATE_BYTES, "big")


def verify(public_key: ec.EllipticCurvePublicKey, data: bytes, signature: bytes) -> bool:
    """Whether ``signature`` (64 bytes r || s) is the key's signature of ``data``."""
    if len(signature) != SIGNATURE_BYTES:
        return False
    r = int.from_bytes(signature[:COORDINATE_BYTES], "big")
    s = int.from_bytes(signature[COORDINATE_BYTES:], "big")
    if r == 0 or s == 0:
        return False
    try:
        public_key.verify(encode_dss_signature(r, s), data, ec.ECDSA(hashes.SHA256()))
    except InvalidSignature:
        return False
    return True


def private_pem(private_key: ec.EllipticCurvePrivateKey) -> bytes:
    return private_key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def public_pem(public_key: ec.EllipticCurvePublicKey) -> str:
    pem = public_key.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    return pem.decode("ascii")


def load_public_key(pem: str, what: str) -> ec.EllipticCurvePublicKey:
    """A PEM SubjectPublicKeyInfo -> the P-256 public key; ValueError naming ``what`` otherwise."""
    try:
        key = serialization.load_pem_public_key(pem.encode("ascii"))
    except (ValueError, UnicodeEncodeError):
        raise ValueError(f"{what}: not a PEM public key") from None
    if not isinstance(key, ec.EllipticCurvePublicKey) or not isinstance(key.curve, ec.SECP256R1):
        raise ValueError(f"{what}: not a P-256 (secp256r1) public key")
    return key


def load_signer(path: Path) -> Signer:
    """A PKCS#8 PEM private key file -> its Signer; ValueError naming the file otherwise."""
    try:
        key = serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
    except FileNotFoundError:
        raise ValueError(f"{path}: file is missing") from None
    except (ValueError, TypeError):
        raise ValueError(f"{path}: not an unencrypted PEM private key") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ValueError(f"{path}: not an elliptic-curve private key")
    return Signer(key)
