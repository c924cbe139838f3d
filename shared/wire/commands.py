"""`v2i keys`: an RSU's signing key and its trust-store entry."""

from __future__ import annotations

import argparse
from pathlib import Path

from shared.io import fail
from shared.wire.trust import generate_rsu_key


def cmd_keys_generate(args: argparse.Namespace) -> int:
    """A P-256 key pair: the private key as RSU_ID.key.pem (owner-only), and its public key added
    to the trust store with its validity period and regions."""
    key_file = args.out / f"{args.rsu_id}.key.pem"
    store = args.trust_store or args.out / "trust-store.yaml"
    try:
        kid = generate_rsu_key(args.rsu_id, key_file, store, args.regions, args.valid_days)
    except ValueError as exc:
        return fail(str(exc))
    print(f"{args.rsu_id}: key {kid.hex()} in {key_file}, trusted in {store}")
    return 0


def add_keys_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("keys", help="RSU signing keys and the vehicles' trust store")
    sub = parser.add_subparsers(dest="keys_command", required=True)
    gen = sub.add_parser("generate", help="a P-256 key pair for one RSU and its trust-store entry")
    gen.add_argument("--rsu-id", required=True, help="the RSU the key signs for")
    gen.add_argument("--out", type=Path, required=True, help="folder for RSU_ID.key.pem")
    gen.add_argument("--trust-store", type=Path, help="trust store to join (default OUT/trust-store.yaml)")
    gen.add_argument("--regions", nargs="+", default=["demo"], help="where it may publish (default demo)")
    gen.add_argument("--valid-days", type=float, default=365, help="validity period from now, in days")
    gen.set_defaults(func=cmd_keys_generate)
