"""Key expressions, session configs and the deploy files: what the transport refuses and how
it says so. Only the no-router case opens a session."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh
from pydantic import ValidationError

from shared.transport import (
    TransportConfigError,
    alive_key,
    bev_key,
    deploy_config,
    heartbeat_key,
    meta_key,
    open_session,
    region_wildcard,
    rsu_of_key,
)
from shared.wire import HeartbeatHeader
from tests.test_transport import free_port


def test_keys_build_and_parse() -> None:
    assert bev_key("r1", "rsu-7") == "v2i/r1/rsu-7/bev"
    assert meta_key("r1", "rsu-7") == "v2i/r1/rsu-7/meta"
    assert heartbeat_key("r1", "rsu-7") == "v2i/r1/rsu-7/heartbeat"
    assert alive_key("r1", "rsu-7") == "v2i/r1/rsu-7/alive"
    assert region_wildcard("r1", "bev") == "v2i/r1/*/bev"
    assert rsu_of_key("v2i/r1/rsu-7/bev") == ("r1", "rsu-7", "bev")
    assert zenoh.KeyExpr(region_wildcard("r1", "bev")).intersects(zenoh.KeyExpr(bev_key("r1", "x")))


@pytest.mark.parametrize("bad", ["a/b", "a*", "$x", "a#b", "q?", "", " pad", "a b", "@demo", "x" * 129])
def test_key_builders_reject_bad_ids(bad: str) -> None:
    with pytest.raises(ValueError, match="rsu_id"):
        bev_key("r1", bad)
    with pytest.raises(ValueError, match="region"):
        region_wildcard(bad, "bev")


def test_keys_and_headers_accept_the_same_names() -> None:
    longest = "x" * 128
    assert bev_key(longest, "a@b") == f"v2i/{longest}/a@b/bev"
    assert HeartbeatHeader(rsu_id=longest, seq=0, ts_us=0, status="ok", stats={}).rsu_id == longest
    for bad in ("a b", "@x", "x" * 129):
        with pytest.raises(ValidationError):
            HeartbeatHeader(rsu_id=bad, seq=0, ts_us=0, status="ok", stats={})


@pytest.mark.parametrize(
    "key, reason",
    [
        ("v2i/r1/*/bev", "forbidden"),
        ("v2i/r1/rsu$1/bev", "forbidden"),
        ("v2i/r1/rsu#1/bev", "forbidden"),
        ("v2i/r1/rsu?1/bev", "forbidden"),
        ("v2i/r1/rsu-1/video", "unknown key kind"),
        ("v2i/r1/bev", "not a V2I key"),
        ("x2i/r1/rsu-1/bev", "not a V2I key"),
        ("v2i/r1/rsu-1/bev/extra", "not a V2I key"),
        ("v2i//rsu-1/bev", "non-empty"),
    ],
)
def test_key_parser_rejects_bad_keys(key: str, reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        rsu_of_key(key)


def test_config_errors_are_one_line(tmp_path: Path) -> None:
    with pytest.raises(TransportConfigError, match="zenoh config file is missing") as missing:
        open_session(tmp_path / "nope.json5")
    broken = tmp_path / "broken.json5"
    broken.write_text('{ mode: "client", connect: { endpoints: [ }')
    with pytest.raises(TransportConfigError, match="invalid zenoh config") as invalid:
        open_session(broken)
    unknown = tmp_path / "unknown.json5"
    unknown.write_text('{ mode: "client", colour: "blue" }')
    with pytest.raises(TransportConfigError, match="unknown field `colour`") as field:
        open_session(unknown)
    for err in (missing, invalid, field):
        assert "\n" not in str(err.value) and ".rs:" not in str(err.value)


def test_session_open_fails_clearly_without_router() -> None:
    with pytest.raises(TransportConfigError, match="cannot open zenoh session"):
        open_session(deploy_config("vehicle"), connect=[f"tcp/127.0.0.1:{free_port()}"])


def test_deploy_configs_are_loopback_without_scouting_or_shm() -> None:
    for name in ("router", "rsu", "vehicle"):
        config = zenoh.Config.from_file(str(deploy_config(name)))
        get = config.get_json  # returns JSON text, not a Python value
        assert json.loads(get("scouting/multicast/enabled")) is False
        assert json.loads(get("transport/shared_memory/enabled")) is False
        endpoints = json.loads(get("listen/endpoints")) + json.loads(get("connect/endpoints"))
        assert endpoints and all(e.startswith("tcp/127.0.0.1:") for e in endpoints)
