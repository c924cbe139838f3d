"""`v2i keys`: an RSU's signing key and its trust-store entry."""

from __future__ import annotations

import argparse
import os
from datetime import UTC, datetime, timedelta
from pathlib import Path

from shared.io import fail
from shared.wire.signing import generate_key, key_id, private_pem, public_pem
from shared.wire.trust import KeyEntry, add_key


def cmd_keys_generate(args: argparse.Namespace) -> int:
    """A P-256 key pair: the private key as RSU_ID.key.pem (owner-only), and its public key added
    to the trust store with its validity period and regions."""
    key_file = args.out / f"{args.rsu_id}.key.pem"
    store = args.trust_store or args.out / "trust-store.yaml"
    if key_file.exists():
        return fail(f"{key_file}: a key is already there (remove it to make a new one)")
    if args.valid_days <= 0:
        return fail(f"--valid-days must be > 0, got {args.valid_days}")
    key = generate_key()
    now = datetime.now(UTC).replace(microsecond=0)
    entry = KeyEntry(
        public_key=public_pem(key.public_key()),
        not_before=now,
        not_after=now + timedelta(days=args.valid_days),
        regions=args.regions,
    )
    try:
        add_key(store, args.rsu_id, entry)
    except ValueError as exc:
        return fail(str(exc))
    args.out.mkdir(parents=True, exist_ok=True)
    fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(private_pem(key))
    print(f"{args.rsu_id}: key {key_id(key.public_key()).hex()} in {key_file}, trusted in {store}")
    return 0


def add_keys_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("keys", help="RSU signing keys and the vehicles' trust store")
    sub = parser.add_subparsers(dest="keys_command", required=True)
    gen = sub.add_parser("generate", help="a P-256 key pair for one RSU and its trust-store entry")
    gen.add_argument("--rsu-id", required=True, help="the RSU the key signs for")
    gen.add_argument("--out", type=Path, required=True, help="folder for RSU_ID.key.pem")
    gen.add_argument("--trust-store", type=Path, help="trust store to join (default OUT/trust-store.yaml)")
    gen.add_argument("--regions", nargs="+", default=["demo"], help="where it may publish (default demo)")
    gen.add_argument("--valid-days", type=int, default=365, help="validity period from now, in days")
    gen.set_defaults(func=cmd_keys_generate)
