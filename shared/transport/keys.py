"""Zenoh key expressions of V2I-HD: ``v2i/<region>/<rsu_id>/<what>``.

``what`` is one of:

* ``bev``: the RSU's BEV feature messages (publisher, newest frame wins on the vehicle);
* ``meta``: the RSU's static meta data: pose, calibration, grid (queryable);
* ``heartbeat``: small periodic status samples (publisher);
* ``alive``: the RSU's liveliness token (present exactly while its session lives);
* ``tile``: the RSU's ground tile, its cameras' view of the road surface (publisher, seldom).

A vehicle subscribes to a whole region with :func:`region_wildcard` and tells RSUs apart
with :func:`rsu_of_key`.
"""

from __future__ import annotations

import re

from pydantic import AfterValidator

from shared.wire.messages import KEY_CHUNK

ROOT = "v2i"
KINDS = ("bev", "meta", "heartbeat", "alive", "tile")
_FORBIDDEN = frozenset("/*$#?")


def check_chunk(value: str, what: str) -> str:
    """``value`` if it is usable as one key chunk; ``ValueError`` naming ``what`` otherwise.

    The rule is the protocol's (``KEY_CHUNK``, docs/PROTOCOL.md section 1), so that no name a
    key accepts is refused in a header: 1 to 128 characters, no whitespace, free of ``/``
    (chunk separator), ``*`` and ``$`` (wildcards), ``#`` and ``?`` (reserved / selector
    parameters), and not starting with ``@`` (Zenoh's reserved chunks).
    """
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} must be a non-empty string, got {value!r}")
    bad = sorted(_FORBIDDEN.intersection(value))
    if bad:
        raise ValueError(f"{what} {value!r} contains forbidden character(s) {' '.join(bad)}")
    if re.search(r"\s", value):
        raise ValueError(f"{what} {value!r} contains whitespace")
    if value.startswith("@"):
        raise ValueError(f"{what} {value!r} starts with '@' (reserved by Zenoh)")
    if not re.fullmatch(KEY_CHUNK, value):
        raise ValueError(f"{what} {value[:40]!r}... is longer than 128 characters")
    return value


def chunk_field(what: str) -> AfterValidator:
    """A pydantic validator checking a config field as the key chunk ``what``."""
    return AfterValidator(lambda value: check_chunk(value, what))


def _key(region: str, rsu_id: str, what: str) -> str:
    return f"{ROOT}/{check_chunk(region, 'region')}/{check_chunk(rsu_id, 'rsu_id')}/{what}"


def bev_key(region: str, rsu_id: str) -> str:
    """Key of the BEV feature messages of one RSU: ``v2i/<region>/<rsu_id>/bev``."""
    return _key(region, rsu_id, "bev")


def meta_key(region: str, rsu_id: str) -> str:
    """Key of the meta data queryable of one RSU: ``v2i/<region>/<rsu_id>/meta``."""
    return _key(region, rsu_id, "meta")


def heartbeat_key(region: str, rsu_id: str) -> str:
    """Key of the heartbeat samples of one RSU: ``v2i/<region>/<rsu_id>/heartbeat``."""
    return _key(region, rsu_id, "heartbeat")


def alive_key(region: str, rsu_id: str) -> str:
    """Key of the liveliness token of one RSU: ``v2i/<region>/<rsu_id>/alive``."""
    return _key(region, rsu_id, "alive")


def tile_key(region: str, rsu_id: str) -> str:
    """Key of the ground tiles of one RSU: ``v2i/<region>/<rsu_id>/tile``."""
    return _key(region, rsu_id, "tile")


def region_wildcard(region: str, what: str) -> str:
    """Key expression matching ``what`` of every RSU in ``region``: ``v2i/<region>/*/<what>``."""
    if what not in KINDS:
        raise ValueError(f"what must be one of {', '.join(KINDS)}, got {what!r}")
    return f"{ROOT}/{check_chunk(region, 'region')}/*/{what}"


def rsu_of_key(key: str) -> tuple[str, str, str]:
    """``(region, rsu_id, what)`` of a concrete key ``v2i/<region>/<rsu_id>/<what>``.

    Raises ``ValueError`` with a one-line reason for anything else (wrong root, wrong number
    of chunks, unknown ``what``, wildcard or reserved characters in an id).
    """
    key = str(key)
    chunks = key.split("/")
    if len(chunks) != 4 or chunks[0] != ROOT:
        raise ValueError(f"not a V2I key (expected {ROOT}/<region>/<rsu_id>/<what>): {key!r}")
    _, region, rsu_id, what = chunks
    check_chunk(region, "region")
    check_chunk(rsu_id, "rsu_id")
    if what not in KINDS:
        raise ValueError(f"unknown key kind {what!r} in {key!r} (expected one of {', '.join(KINDS)})")
    return region, rsu_id, what
