"""Transport between RSUs and vehicles: Zenoh sessions, keys, asyncio bridge, radio link emulation."""

from shared.transport.bridge import (
    LatestSlot,
    LivelinessWatcher,
    Received,
    declare_alive,
    query_once,
    serve_queryable,
    subscribe_latest,
)
from shared.transport.keys import (
    alive_key,
    bev_key,
    heartbeat_key,
    meta_key,
    region_wildcard,
    rsu_of_key,
)
from shared.transport.link import PROFILES, EmulatedLink, LinkProfile, LinkSender, get_profile
from shared.transport.session import TransportConfigError, deploy_config, open_session

__all__ = [
    "PROFILES",
    "EmulatedLink",
    "LatestSlot",
    "LinkProfile",
    "LinkSender",
    "LivelinessWatcher",
    "Received",
    "TransportConfigError",
    "alive_key",
    "bev_key",
    "declare_alive",
    "deploy_config",
    "get_profile",
    "heartbeat_key",
    "meta_key",
    "open_session",
    "query_once",
    "region_wildcard",
    "rsu_of_key",
    "serve_queryable",
    "subscribe_latest",
]
