"""The vehicle's gate: what an RSU message must pass before it may enter the mailbox.

Checked in the Zenoh callback, so that a flood of bad messages is turned away before it can
push the real RSU's newest message out of the newest-wins mailbox
(shared/transport/bridge.py ``LatestSlot``). A message must:

1. open as an envelope (size, msgpack, version, type; the header still unread) and carry a
   signature that a trusted key made over the bytes as received (shared/wire/trust.py
   ``Acceptance.signer``): nothing the sender wrote is parsed further before it is authentic;
2. have a valid header of the expected kind, naming the RSU whose key it came on;
3. be stamped within the acceptance window of the vehicle's clock at arrival: at most
   ``future_ms`` ahead (a clock a little fast; one far ahead would make the vehicle think the RSU
   was already past its frames) and at most ``max_age_ms`` old (C2C-CC's 40 ms and 2 s);
4. come from an RSU whose signed ``meta`` the vehicle has verified, for the model it runs
   (vehicle_client/rsu_meta.py): a liveliness token alone proves nothing;
5. not be a replay: the same (kind, RSU, seq, capture time) as one accepted within the window
   (a restarted RSU counts seq from 0 again, but with new capture times). The same signed bytes
   always carry the same identity, so this also refuses a copy with the signature's other valid
   form (r, n - s), which a cache of signatures would let through;
6. be signed by a key the trust store holds for that RSU, region and time (``permits``).

Each failure is a named reason the report counts. The whole check costs about 0.3 ms for a
38 KB message, most of it the ECDSA verification (benchmarks/bench_signing.py); random bytes,
unsigned messages and unknown keys are turned away before it.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable

from shared.transport.bridge import Received
from shared.wire import Decoded, WireError, open_envelope, read_header
from shared.wire.trust import Acceptance
from vehicle_client.rsu_feed import checked_from_rsu

# the reasons the gate adds to the envelope's and the signature's
FROM_FUTURE, TOO_OLD, REPLAY = "from_future", "too_old", "replay"
NO_META, WRONG_MODEL = "no_meta", "wrong_model"  # no verified meta / its meta names another model
REPLAY_ENTRIES = 65536  # a bound on the cache under any flood: far more than 2 s of every RSU in range


def stamp_us(msg: Decoded) -> int:
    """When the message says it was made: its capture time (bev, tile) or send time (heartbeat)."""
    header = msg.header
    stamp = getattr(header, "capture_ts_us", None)  # 0 is a time too
    return int(header.ts_us if stamp is None else stamp)  # type: ignore[union-attr]


class ReplayCache:
    """The identities of the messages accepted within the last ``window_us``; thread-safe (Zenoh
    callbacks of several subscribers may run at once)."""

    def __init__(self, window_us: int) -> None:
        self.window_us = window_us
        self._seen: OrderedDict[tuple, int] = OrderedDict()  # identity -> its stamp, oldest first
        self._lock = threading.Lock()

    def seen(self, identity: tuple) -> bool:
        with self._lock:
            return identity in self._seen

    def add(self, identity: tuple, stamp: int, now_us: int) -> bool:
        """Remember an accepted message, False if it already is (a copy let in by another thread
        since ``seen``); forget those past the window (older ones are rejected as too old
        anyway, so they need no entry)."""
        with self._lock:
            if identity in self._seen:
                return False
            self._seen[identity] = stamp
            while self._seen and (
                len(self._seen) > REPLAY_ENTRIES or next(iter(self._seen.values())) < now_us - self.window_us
            ):
                self._seen.popitem(last=False)
            return True


class Gate:
    """``meta_state(rsu_id)``: None while no signed meta of the RSU is verified, ``WRONG_MODEL``
    when its meta names another model, ``"ok"`` when it may be fused (vehicle_client/rsu_meta.py)."""

    def __init__(
        self,
        acceptance: Acceptance,
        meta_state: Callable[[str], str | None],
        future_ms: float = 40.0,
        max_age_ms: float = 2000.0,
    ) -> None:
        self.acceptance, self.meta_state = acceptance, meta_state
        self.future_us, self.max_age_us = int(future_ms * 1e3), int(max_age_ms * 1e3)
        self.replays = ReplayCache(self.future_us + self.max_age_us)

    def in_window(self, msg: Decoded, now_us: int) -> str | None:
        """FROM_FUTURE / TOO_OLD, or None when ``msg``'s stamp is within the window."""
        age_us = now_us - stamp_us(msg)
        if age_us < -self.future_us:
            return FROM_FUTURE
        return TOO_OLD if age_us > self.max_age_us else None

    def reason(self, item: Received, kind: str) -> str | None:
        """Why ``item`` may not enter the mailbox, or None to let it in (and remember it)."""
        try:
            env = open_envelope(item.payload)
            key, why = self.acceptance.signer(env)
            if why is not None:
                return why
            msg = checked_from_rsu(read_header(env), item.key, kind)
        except WireError as exc:
            return exc.reason
        except ValueError:
            return "bad_key"
        why = self.in_window(msg, item.recv_us)
        if why is not None:
            return why
        header = msg.header
        state = self.meta_state(header.rsu_id)
        if state != "ok":
            return state or NO_META
        identity = (kind, header.rsu_id, header.seq, stamp_us(msg))  # type: ignore[union-attr]
        if self.replays.seen(identity):
            return REPLAY
        why = self.acceptance.permits(key, msg, item.recv_us)
        if why is not None:
            return why
        # checked again as it is remembered: a copy checked at the same time may have got in first
        return None if self.replays.add(identity, stamp_us(msg), item.recv_us) else REPLAY

    def check(self, kind: str) -> Callable[[Received], str | None]:
        """The check ``subscribe_latest`` runs on each ``kind`` sample in the Zenoh callback."""
        return lambda item: self.reason(item, kind)
