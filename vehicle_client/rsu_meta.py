"""The signed ``meta`` of each live RSU: what makes its messages fusable at all.

A liveliness token only says that some session holds a key; anyone who can reach the router can
declare one. So when an RSU's token appears, the vehicle queries its ``meta`` and fuses nothing of
that RSU until one reply verifies (the trust store's key for that RSU, region and time) and
names the model this vehicle was trained with (``model_id``: the RSU half's weights, see
shared/checkpoint.py ``rsu_half_id``) in the vehicle's region, on the grid its fusion expects.
Every reply is checked, not just the first, so a fake queryable answering first cannot lock the
real RSU out. When the token leaves (the RSU stopped or died), its meta is forgotten (after a
grace for its last messages in flight, which are not fused): a restarted RSU is verified
again, whatever model it came back with.
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter

import zenoh

from shared.data.replay import now_us
from shared.transport.bridge import LivelinessWatcher
from shared.transport.keys import meta_key
from shared.wire import GridSpec, MetaHeader, WireError, decode_message
from shared.wire.trust import Acceptance
from vehicle_client.gate import WRONG_MODEL

OK = "ok"
QUERY_TIMEOUT_S = 1.0
RETRY_S = 0.5  # an RSU whose meta did not verify is asked again this often (it may be starting)
LEFT_GRACE_S = 2.0  # the acceptance window's age: no message of a departed RSU is younger


class MetaBook:
    """Per live RSU of ``region``: OK once its meta verified, WRONG_MODEL when it names another
    model; absent while none did. ``state`` is read from Zenoh callbacks (a dict lookup)."""

    def __init__(
        self, session: zenoh.Session, region: str, acceptance: Acceptance, model_id: str, grid: GridSpec
    ) -> None:
        self.session, self.region, self.acceptance = session, region, acceptance
        self.model_id, self.grid = model_id, grid
        self.states: dict[str, str] = {}
        self.metas: dict[str, MetaHeader] = {}
        self.rejected: Counter[str] = Counter()  # meta replies refused, by reason
        self.left: dict[str, float] = {}  # rsu_id -> when its token left (time.monotonic)
        self.ever_verified: set[str] = set()  # for the report: RSUs leave (their metas go) at its end

    def state(self, rsu_id: str) -> str | None:
        return self.states.get(rsu_id)

    def fusable(self, live: set[str]) -> set[str]:
        """The live RSUs whose messages may be fused."""
        return {rsu_id for rsu_id in live if self.states.get(rsu_id) == OK}

    def judge(self, payload: bytes, rsu_id: str) -> str:
        """One meta reply -> OK, WRONG_MODEL, or the reason it is refused (counted)."""
        try:
            msg = decode_message(payload)
            if msg.type != "meta":
                raise WireError("bad_type", f"expected a meta message, got {msg.type}")
            header: MetaHeader = msg.header  # type: ignore[assignment]
            if header.rsu_id != rsu_id or header.region != self.region:
                raise WireError("bad_header", f"meta of {header.rsu_id} in {header.region} on {rsu_id}'s key")
            why = self.acceptance.reason(msg, now_us())
            if why is not None:
                raise WireError(why, f"meta of {rsu_id} not accepted: {why}")
        except WireError as exc:
            self.rejected[exc.reason] += 1
            return exc.reason
        if header.model_id != self.model_id or header.grid != self.grid:
            self.rejected[WRONG_MODEL] += 1
            return WRONG_MODEL
        self.metas[rsu_id] = header
        self.ever_verified.add(rsu_id)
        return OK

    def ask(self, rsu_id: str) -> str | None:
        """Query the RSU's meta and judge every reply: OK if one verifies, else the best other
        outcome (WRONG_MODEL before a refusal), None without any reply. Blocking: run it off the loop."""
        outcomes = []
        for reply in self.session.get(meta_key(self.region, rsu_id), timeout=QUERY_TIMEOUT_S):
            if reply.ok is None:
                continue
            outcome = self.judge(reply.ok.payload.to_bytes(), rsu_id)
            if outcome == OK:
                return OK
            outcomes.append(outcome)
        return WRONG_MODEL if WRONG_MODEL in outcomes else None

    def live(self, alive: LivelinessWatcher) -> set[str]:
        return {rsu_id for region, rsu_id in alive.alive_rsus() if region == self.region}

    async def follow(self, alive: LivelinessWatcher) -> None:
        """Until cancelled: verify the meta of each RSU whose token appears; forget those that leave."""
        loop = asyncio.get_running_loop()
        while True:
            alive.changed.clear()  # before reading: a change while we ask is not missed
            live, now = self.live(alive), time.monotonic()
            self.forget_the_gone(live, now)
            for rsu_id in live - self.fusable(live):
                outcome = await loop.run_in_executor(None, self.ask, rsu_id)
                if outcome is not None and rsu_id in self.live(alive):
                    self.states[rsu_id] = outcome
            waiting = bool(live - self.fusable(live))
            try:
                await asyncio.wait_for(alive.changed.wait(), RETRY_S if waiting else 1.0)
            except TimeoutError:
                pass

    def forget_the_gone(self, live: set[str], now: float) -> None:
        """An RSU whose token left keeps its meta for ``LEFT_GRACE_S``: the messages it sent last
        may still be on their way (they are not fused: it is not live). One that comes back, or
        stays away longer, is verified afresh."""
        for gone in set(self.states) - live - set(self.left):
            self.left[gone] = now
        for rsu_id, since in list(self.left.items()):
            if rsu_id in live or now - since > LEFT_GRACE_S:
                del self.left[rsu_id]
                self.states.pop(rsu_id, None)
                self.metas.pop(rsu_id, None)

    async def settle(self, alive: LivelinessWatcher, timeout_s: float) -> None:
        """Wait until every live RSU's meta has an outcome (the first frame then knows what to fuse)."""
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout_s
        while loop.time() < end and not self.live(alive) <= set(self.states):
            await asyncio.sleep(0.01)

    def counts(self) -> dict:
        return {"verified": sorted(self.ever_verified), "rejected": dict(self.rejected)}
