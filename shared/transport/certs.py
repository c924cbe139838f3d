"""A local test CA, the TLS certificates of a V2I-HD deployment and its ready Zenoh TLS configs.

::

    python -m shared.transport.certs --out certs --rsu rsu0 rsu1 --vehicle veh0 veh1

writes into ``certs/``:

* ``ca.pem``: the CA certificate every session trusts (``root_ca_certificate``);
* ``router.pem`` / ``router.key``: the router's server certificate, naming ``localhost`` and
  ``127.0.0.1`` (and ``--router-host``) as subject alternative names, which the clients verify;
* ``rsu-<name>.pem`` / ``.key`` and ``vehicle-<name>.pem`` / ``.key``: one client certificate per
  identity, common name ``rsu:<name>`` or ``vehicle:<name>``: the router's access control matches
  these names (``cert_common_names``), so the role is part of what the CA signed;
* ``router.json5``, ``rsu-<name>.json5``, ``vehicle-<name>.json5``: the templates of
  ``deploy/zenoh/tls/`` with the absolute certificate paths, the endpoint and the router's lists
  of RSU and vehicle names filled in (Zenoh resolves relative paths against the working folder
  of each process, not the config's, so the files name absolute ones).

Private keys are written readable by their owner only (0600). The CA's private key is never
written: nobody can issue another identity from this folder later. To add one, run the command
again for every identity (a new CA) and restart the router and every client.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

TEMPLATES = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "tls"
DEFAULT_PORT = 7447
ROLES = ("rsu", "vehicle")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
Key = ec.EllipticCurvePrivateKey


def common_name(role: str, name: str) -> str:
    """The certificate common name of identity ``name`` in ``role``: ``rsu:rsu0``, ``vehicle:veh0``.

    The role prefix keeps an RSU and a vehicle of the same name apart in the router's ACL."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    if not _NAME.fullmatch(name):
        raise ValueError(f"{role} name {name!r}: use 1-64 of A-Z a-z 0-9 _ . - (not starting with _ . -)")
    return f"{role}:{name}"


@dataclass(frozen=True)
class Identity:
    """One certificate of the deployment: its files' stem in the output folder and its common name."""

    stem: str  # "router", "rsu-rsu0", "vehicle-veh0"
    cn: str


def new_key() -> Key:
    """A P-256 key: small, fast, and one of the curves rustls (Zenoh's TLS) accepts."""
    return ec.generate_private_key(ec.SECP256R1())


def _builder(
    subject: str, issuer: x509.Name, public: ec.EllipticCurvePublicKey, days: float
) -> x509.CertificateBuilder:
    now = dt.datetime.now(dt.UTC)
    return (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
        .issuer_name(issuer)
        .public_key(public)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))  # a peer whose clock is a little behind
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(public), critical=False)
    )


def make_ca(days: float) -> tuple[Key, x509.Certificate]:
    """A self-signed CA that may sign end-entity certificates only (path length 0)."""
    key = new_key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "V2I-HD test CA")])
    cert = (
        _builder("V2I-HD test CA", name, key.public_key(), days)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_usage(cert_sign=True), critical=True)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _usage(cert_sign: bool = False) -> x509.KeyUsage:
    return x509.KeyUsage(
        digital_signature=not cert_sign,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=cert_sign,
        crl_sign=cert_sign,
        encipher_only=False,
        decipher_only=False,
    )


def issue(
    ca_key: Key, ca: x509.Certificate, cn: str, days: float, server_names: Sequence[str] = ()
) -> tuple[Key, x509.Certificate]:
    """A certificate for ``cn`` signed by ``ca``: a server one (TLS server auth, ``server_names`` as
    DNS / IP subject alternative names, which is what a client checks) when names are given, a
    client one (TLS client auth, for mTLS) otherwise."""
    key = new_key()
    builder = (
        _builder(cn, ca.subject, key.public_key(), days)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_usage(), critical=True)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
    )
    if server_names:
        builder = builder.add_extension(
            x509.SubjectAlternativeName([_general_name(n) for n in server_names]), critical=False
        )
        purpose = ExtendedKeyUsageOID.SERVER_AUTH
    else:
        purpose = ExtendedKeyUsageOID.CLIENT_AUTH
    builder = builder.add_extension(x509.ExtendedKeyUsage([purpose]), critical=False)
    return key, builder.sign(ca_key, hashes.SHA256())


def _general_name(name: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)


def write_key(path: Path, key: Key) -> None:
    """``key`` as unencrypted PKCS#8 PEM (what Zenoh reads), created readable by its owner only
    (0600 from the start: never briefly world-readable); an existing file is replaced."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(
            key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
            )
        )


def write_cert(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def render(template: str, values: dict[str, str | list[str]]) -> str:
    """A template of ``deploy/zenoh/tls`` with its ``@NAME@`` placeholders, which all stand inside
    json5 strings, replaced by their values (escaped as json string contents). A list value fills
    a placeholder that stands alone in its string, ``["@RSU_CNS@"]``, with one string per item."""
    for name, value in values.items():
        items = [value] if isinstance(value, str) else value
        template = template.replace(f"@{name}@", '", "'.join(json.dumps(v)[1:-1] for v in items))
    left = re.findall(r"@[A-Z_]+@", template)
    if left:
        raise ValueError(f"template placeholder {left[0]} has no value")
    return template


def make_deployment(
    out: Path,
    rsus: Sequence[str],
    vehicles: Sequence[str],
    days: float = 365.0,
    router_host: str = "127.0.0.1",
    port: int = DEFAULT_PORT,
    templates: Path = TEMPLATES,
) -> dict[str, Path]:
    """Write the CA, every certificate and key, and the ready configs into ``out``.

    Returns the config files by identity stem (``router``, ``rsu-rsu0``, ``vehicle-veh0``, ...).
    Raises ``ValueError`` for a bad name, a duplicate, no RSU or no vehicle, a bad period or port.
    Files of the same names are replaced; others in ``out`` (an earlier run's) are left alone.
    """
    if not rsus or not vehicles:  # the router's ACL subjects: an empty name list is no subject
        raise ValueError("name at least one --rsu and one --vehicle")
    roles = (("rsu", rsus), ("vehicle", vehicles))
    identities = [Identity(f"{role}-{n}", common_name(role, n)) for role, names in roles for n in names]
    stems = [i.stem for i in identities]
    duplicate = next((s for s in stems if stems.count(s) > 1), None)
    if duplicate:
        raise ValueError(f"{duplicate.replace('-', ' ', 1)} is named twice")
    if days <= 0:
        raise ValueError(f"the validity period must be > 0 days, got {days}")
    if not 1 <= port <= 65535:
        raise ValueError(f"the port must be 1-65535, got {port}")
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    ca_key, ca = make_ca(days)
    write_cert(out / "ca.pem", ca)
    server_names = list(dict.fromkeys(["localhost", "127.0.0.1", router_host]))
    for ident in [Identity("router", "router"), *identities]:
        key, cert = issue(ca_key, ca, ident.cn, days, server_names if ident.stem == "router" else ())
        write_key(out / f"{ident.stem}.key", key)
        write_cert(out / f"{ident.stem}.pem", cert)

    host = f"[{router_host}]" if ":" in router_host else router_host  # an IPv6 address
    values: dict[str, str | list[str]] = {
        "CERTS": str(out),
        "ENDPOINT": f"tls/{host}:{port}",
        "RSU_CNS": [common_name("rsu", n) for n in rsus],
        "VEHICLE_CNS": [common_name("vehicle", n) for n in vehicles],
    }
    configs = {"router": out / "router.json5"}
    configs["router"].write_text(render((templates / "router.json5").read_text(), values))
    for ident in identities:
        role = ident.stem.split("-", 1)[0]
        configs[ident.stem] = out / f"{ident.stem}.json5"
        text = render((templates / f"{role}.json5").read_text(), {**values, "NAME": ident.stem})
        configs[ident.stem].write_text(text)
    return configs


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m shared.transport.certs",
        description="Make a test CA, TLS certificates (mTLS) and ready Zenoh TLS configs for a deployment.",
    )
    parser.add_argument("--out", type=Path, required=True, help="folder for the certificates and configs")
    parser.add_argument("--rsu", nargs="*", default=[], metavar="NAME", help="RSU identities (CN rsu:NAME)")
    parser.add_argument(
        "--vehicle", nargs="*", default=[], metavar="NAME", help="vehicle identities (CN vehicle:NAME)"
    )
    parser.add_argument("--days", type=float, default=365.0, help="validity of every certificate")
    parser.add_argument(
        "--router-host",
        default="127.0.0.1",
        help="the router's address in the configs and its certificate (localhost / 127.0.0.1 always)",
    )
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="the router's TLS port in the configs")
    args = parser.parse_args(argv)
    try:
        configs = make_deployment(args.out, args.rsu, args.vehicle, args.days, args.router_host, args.port)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({stem: str(path) for stem, path in configs.items()}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
