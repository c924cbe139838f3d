"""Open a Zenoh session from one of the json5 files in ``deploy/zenoh``.

The file gives the deployment (mode, router endpoint, no scouting, no shared memory); a caller
may override the mode and the endpoints, e.g. a test that runs its router on a free port::

    session = open_session(deploy_config("vehicle"), connect=["tcp/127.0.0.1:40123"])
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Literal

import zenoh

Mode = Literal["peer", "client", "router"]
DEPLOY_DIR = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"


class TransportConfigError(ValueError):
    """A Zenoh config file is missing or invalid, or a session cannot be opened."""


def deploy_config(name: str) -> Path:
    """Path of ``deploy/zenoh/<name>.json5`` (``router``, ``rsu`` or ``vehicle``)."""
    return DEPLOY_DIR / f"{name}.json5"


def one_line(exc: BaseException) -> str:
    """A zenoh error message on one line, without the Rust source locations in it."""
    text = re.sub(r"\s+at /\S+?\.rs:\d+\.?", "", str(exc))
    return " ".join(text.split()) or type(exc).__name__


def load_config(config_path: Path | None) -> zenoh.Config:
    """The Zenoh config in ``config_path``; without a path, a loopback-only default.

    The default has multicast scouting and shared memory off and listens on
    ``tcp/127.0.0.1:<any port>`` (Zenoh's own default would listen on every interface).
    """
    if config_path is None:
        config = zenoh.Config()
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("transport/shared_memory/enabled", "false")
        config.insert_json5("listen/endpoints", json.dumps([LOOPBACK_ANY_PORT]))
        return config
    path = Path(config_path)
    if not path.is_file():
        raise TransportConfigError(f"{path}: zenoh config file is missing")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise TransportConfigError(f"{path}: invalid zenoh config: {one_line(exc)}") from None


def open_session(
    config_path: Path | None,
    mode: Mode | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
) -> zenoh.Session:
    """Open a session from ``config_path``, with ``mode`` / endpoints overridden where given.

    ``connect`` and ``listen`` replace the file's endpoint lists (an empty list clears one).
    Raises :class:`TransportConfigError` with a one-line message for a missing or invalid
    file, a bad override, or a session that cannot be opened (e.g. no router listening).
    Close the session (``with`` or ``close()``): an open one can hang interpreter exit.
    """
    config = load_config(config_path)
    where = str(config_path) if config_path is not None else "default config"
    overrides: dict[str, object] = {}
    if mode is not None:
        overrides["mode"] = mode
    if connect is not None:
        overrides["connect/endpoints"] = list(connect)
    if listen is not None:
        overrides["listen/endpoints"] = list(listen)
    for key, value in overrides.items():
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise TransportConfigError(f"{where}: bad override {key}={value!r}: {one_line(exc)}") from None
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise TransportConfigError(f"{where}: cannot open zenoh session: {one_line(exc)}") from None


def block_qos() -> dict:
    """Large frames: BLOCK congestion control (DROP loses whole frames under any pressure);
    express: sent at once, never held back to be batched with the next message."""
    return {
        "congestion_control": zenoh.CongestionControl.BLOCK,
        "priority": zenoh.Priority.DATA_HIGH,
        "express": True,
    }
