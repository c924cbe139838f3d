"""`v2i vehicle`: replay the ego front camera, fuse the RSU features in range, decode the map,
write every frame's vector map and a report of latency, bandwidth and accuracy.

The loop runs on asyncio (uvloop); Zenoh callbacks only hand bytes to a newest-frame-wins
slot, and inference runs in a worker thread so the loop keeps receiving while it computes.
"""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
import uvloop
import zenoh

from shared.checkpoint import require_rsu_half, rsu_half_id
from shared.data.format import DatasetError
from shared.data.replay import ReplayClock, cancel_on_sigterm, now_us
from shared.data.sample import Sample
from shared.io import write_json_atomic
from shared.metrics.chamfer_ap import FrameVectors, evaluate
from shared.metrics.report import build_report, format_report, frame_times, rsu_warning
from shared.model.inputs import front_inputs
from shared.node import load_node
from shared.pipeline.ground_tile import TileView
from shared.pipeline.pipeline import DrivePosition, FrameInputs
from shared.transport.bridge import LatestSlot, LivelinessWatcher, Received, subscribe_latest
from shared.transport.keys import region_wildcard, rsu_of_key
from shared.transport.link_arrival import ArrivalHold
from shared.transport.session import deploy_config, open_session
from shared.wire import GridSpec
from shared.wire.trust import Acceptance, load_trust_store
from vehicle_client.config import VehicleConfig
from vehicle_client.gate import Gate
from vehicle_client.outputs import MapWriter
from vehicle_client.rsu_feed import RsuFeed, RsuFrame
from vehicle_client.rsu_meta import MetaBook
from vehicle_client.tile_feed import TileFeed

# how long a vehicle waits at its start for the liveliness tokens of RSUs already up, and then
# for their signed meta
LIVELINESS_HISTORY_S = 0.5
META_SETTLE_S = 1.0


class Vehicle:
    def __init__(self, cfg: VehicleConfig) -> None:
        self.cfg = cfg
        self.acceptance = acceptance_of(cfg)  # a bad trust store fails before the model loads
        self.ds, self.sequence, self.samples, self.pipeline, ckpt = load_node(cfg)
        self.network = self.pipeline.network
        if cfg.use_rsu:
            require_rsu_half(ckpt, "fuse RSU messages")
        self.model_id = rsu_half_id(ckpt)  # what an RSU's meta must name for its messages to be fused
        self.metas: MetaBook | None = None
        self.frames: list[dict] = []  # per-frame measurements for the report
        self.preds: list[FrameVectors] = []
        self.gts: list[FrameVectors] = []
        self.frame_errors = 0  # frames skipped: their camera image is missing or unreadable
        self.tiles: TileFeed | None = None  # the RSU ground tiles, if the refiner reads them (run)
        self.last_done_us = 0  # when the previous frame's map was done (wall clock)

    def encode_front(self, sample: Sample) -> tuple[torch.Tensor, dict, float]:
        """Front camera -> ego BEV (1, C, He, We), the camera's inputs (``front_inputs``, which the
        refiners read again) and the ms; runs in the worker thread."""
        start = time.perf_counter()
        x = front_inputs(sample, self.ds.load_image(sample.front), self.network.cfg)
        with torch.no_grad():
            ego = self.network.encode_ego(
                x["front"][None], x["front_intrinsics"][None], x["cam_from_ego"][None]
            )
        return ego, x, (time.perf_counter() - start) * 1e3

    def decode(
        self, sample: Sample, ego: torch.Tensor, front: dict, rsu: RsuFrame | None, tile: TileView | None
    ) -> tuple[list, float]:
        """Ego BEV (+ RSU message) -> the frame's scored map (``MapPipeline.frame``: fusion, the
        decoder and the profile's stages, which read the RSU's ground tile too, if given), and
        the ms; worker thread."""
        start = time.perf_counter()
        camera = (front[k][None] for k in ("front", "front_intrinsics", "cam_from_ego"))
        drive = [DrivePosition(sample.sequence, sample.frame, sample.ego_pose)]
        inputs = FrameInputs(torch.tensor([rsu is not None]), *camera, [tile], drive)
        message = grid_from_ego = None
        if rsu is not None:
            world_from_grid = rsu.header.world_from_grid.to_pose()
            grid_from_ego = torch.from_numpy(
                (world_from_grid.inverse() @ sample.ego_pose).as_matrix()
            ).float()[None]
            message = torch.from_numpy(rsu.tensor)[None]
        items = self.pipeline.frame(ego, inputs, message, grid_from_ego)
        return items, (time.perf_counter() - start) * 1e3

    async def run(self) -> dict:
        cfg = self.cfg
        loop = asyncio.get_running_loop()
        worker = ThreadPoolExecutor(1)
        slot: LatestSlot[Received] = LatestSlot(loop)
        ncfg = self.network.cfg
        rsu_grid = ncfg.rsu_bev.to_grid()
        shape = (ncfg.bottleneck_channels + 1, *rsu_grid.shape)
        feed = RsuFeed(slot, shape, GridSpec.of(rsu_grid))
        tile_slot: LatestSlot[Received] = LatestSlot(loop)
        cells = self.pipeline.tile_grid
        if cfg.use_rsu and cells is not None:
            self.tiles = TileFeed(tile_slot, GridSpec.of(cells), cfg.tile_max_age_s)
        # a vehicle-only run (the baseline) has nothing to receive: it needs no router
        session = (
            open_session(cfg.zenoh_config or deploy_config("vehicle"), connect=cfg.connect)
            if cfg.use_rsu
            else None
        )
        subscriber, tile_subscriber, alive, writer, following = None, None, None, None, None
        # the emulated radio link's receiving end; a vehicle-only run has no link to emulate (the
        # tiles' own, so that the report's link counts stay the BEV messages')
        hold = ArrivalHold() if cfg.link_stamps and cfg.use_rsu else None
        tile_hold = ArrivalHold() if cfg.link_stamps and self.tiles is not None else None
        run_start = time.perf_counter()
        try:
            # opened once the session is: a vehicle that cannot connect leaves the last run's map
            writer = MapWriter(cfg.out, cfg.show_score)
            if cfg.use_rsu:
                assert self.acceptance is not None and session is not None
                grid = GridSpec.of(rsu_grid)
                self.metas = MetaBook(session, cfg.region, self.acceptance, self.model_id, grid)
                gate = Gate(self.acceptance, self.metas.state, cfg.future_ms, cfg.max_age_ms)

                def subscribe(
                    what: str, into: LatestSlot[Received], held: ArrivalHold | None
                ) -> zenoh.Subscriber:
                    """Every RSU's ``what`` of the region, one slot entry per RSU."""
                    key = region_wildcard(cfg.region, what)
                    rsu = lambda item: rsu_of_key(item.key)[1]  # noqa: E731
                    check = gate.check(what)
                    return subscribe_latest(session, key, loop, into, key_fn=rsu, hold=held, check=check)

                # the RSUs already up, and their metas verified, before the first message may
                # arrive: one that came before its RSU's meta would be refused (no_meta)
                alive = LivelinessWatcher(session, region_wildcard(cfg.region, "alive"), loop)
                # their tokens arrive a few ms after the watcher is declared: without them the
                # first frame would see no RSU and not wait for one
                await alive.wait_until(bool, LIVELINESS_HISTORY_S)
                following = asyncio.create_task(self.metas.follow(alive))
                await self.metas.settle(alive, META_SETTLE_S)
                subscriber = subscribe("bev", slot, hold)
                if self.tiles is not None:
                    tile_subscriber = subscribe("tile", tile_slot, tile_hold)
            # started after that wait (without a shared start), so that no frame runs behind it
            clock = ReplayClock(cfg.start_wall_us or now_us(), self.samples[0].timestamp_us, cfg.speed)
            await clock.sleep_until(self.samples[0].timestamp_us)
            run_start = time.perf_counter()  # the wait for the shared start is not part of the run
            for sample in self.samples:
                try:
                    await self.frame(sample, clock, feed, alive, worker, writer)
                except DatasetError as exc:  # an unreadable camera image: the frame is skipped, not fatal
                    self.frame_errors += 1
                    self.gts.append(FrameVectors(sample.token, sample.gt))  # scored as all missed
                    print(f"frame {sample.token} skipped: {str(exc).splitlines()[0]}", flush=True)
        finally:
            if following is not None:
                following.cancel()
            for sub in (subscriber, tile_subscriber):
                if sub is not None:
                    sub.undeclare()
            if alive is not None:
                alive.close()
            if session is not None:
                session.close()
            for arrivals in (hold, tile_hold):
                if arrivals is not None:
                    arrivals.close()
            worker.shutdown(wait=False)
            if writer is not None:
                writer.close()
            report = self.report(feed, hold, time.perf_counter() - run_start)
        return report

    async def frame(
        self,
        sample: Sample,
        clock: ReplayClock,
        feed: RsuFeed,
        alive: LivelinessWatcher | None,
        worker: ThreadPoolExecutor,
        writer: MapWriter,
    ) -> None:
        """One ego frame: wait for its capture time, encode the own camera while the RSU frame is
        picked (sync mode may wait for it), fuse and decode, write, measure."""
        cfg = self.cfg
        loop = asyncio.get_running_loop()
        await clock.sleep_until(sample.timestamp_us)
        ego_us = clock.wall_us(sample.timestamp_us)  # when the front camera fired
        encoding = loop.run_in_executor(worker, self.encode_front, sample)
        start = now_us()
        rsu, stale = None, False
        if alive is not None and self.metas is not None:
            ego_xy = sample.ego_pose.translation[:2]
            live = self.metas.fusable({rsu_id for _, rsu_id in alive.alive_rsus()})
            # the match window and the staleness budget are spans of the drive's own time: a
            # replay at speed s stamps captures 1/s as far apart on the wall clock
            stretch = 1.0 / cfg.speed if cfg.speed > 0 else 1.0
            window = cfg.match_window_ms * stretch if cfg.sync == "sync" else None
            if window is not None:
                await feed.wait_for_match(ego_us, window, cfg.deadline_ms / 1e3, ego_xy, live)
            rsu, stale = feed.best(ego_us, cfg.staleness_ms * stretch, window, ego_xy, live)
        waited_ms = (now_us() - start) / 1e3
        ego, front, encode_ms = await encoding
        tile = None
        if self.tiles is not None:
            fused = rsu.header.rsu_id if rsu is not None else None
            tile = self.tiles.view(ego_us, sample.ego_pose, fused)
        items, decode_ms = await loop.run_in_executor(worker, self.decode, sample, ego, front, rsu, tile)
        done = now_us()
        self.record(sample, rsu, stale, ego_us, done, waited_ms, encode_ms, decode_ms)
        info = (
            None
            if rsu is None
            else {
                "rsu_id": rsu.header.rsu_id,
                "seq": rsu.header.seq,
                "age_ms": round((ego_us - rsu.header.capture_ts_us) / 1e3, 1),
            }
        )
        writer.write(sample.token, sample.timestamp_us, sample.ego_pose, items, info, self.frames[-1])
        self.preds.append(FrameVectors(sample.token, [e for e, _ in items], np.array([s for _, s in items])))
        self.gts.append(FrameVectors(sample.token, sample.gt))

    def report(self, feed: RsuFeed, hold: ArrivalHold | None, duration_s: float) -> dict:
        """Written even when the run is cut short (SIGTERM), over the frames done so far."""
        rejected = feed.rejected + feed.slot.rejected_by
        counts = {
            # every message that reached the vehicle: decoded, overwritten unread, or unkeyable
            "received": feed.received + feed.slot.dropped_stale + feed.slot.rejected,
            "used": len(feed.used),
            "stale": feed.stale_count(),
            "rejected": dict(rejected),
        }
        accuracy = evaluate(self.preds, self.gts)
        report = build_report(self.frames, counts, feed.bytes, duration_s, accuracy)
        report.update({"sequence": self.sequence, "sync": self.cfg.sync, "use_rsu": self.cfg.use_rsu})
        report["signed"] = self.cfg.use_rsu and self.cfg.trust_store is not None
        if self.cfg.use_rsu and self.cfg.trust_store is None:
            report["warning_unsigned"] = "unsigned testbed run (--allow-unsigned): any message was fused"
        report["warning"] = rsu_warning(report)
        report["frame_errors"] = self.frame_errors  # skipped frames; their GT counts as missed
        # how the map was made: the profile's stages and their settings
        report["profile"] = self.cfg.profile
        report["runtime"] = self.cfg.runtime  # torch, or the --onnx export on onnxruntime
        report["pipeline"] = self.pipeline.cfg.model_dump(mode="json")
        if hold is not None:
            report["link_emulation"].update(hold.counts())
        # the RSU ground tiles the refiners read (None: they read none, or a vehicle-only run)
        report["tiles"] = self.tiles.counts() if self.tiles is not None else None
        # the RSUs whose signed meta named this model, and the meta replies refused
        report["rsu_meta"] = {"model_id": self.model_id, **(self.metas.counts() if self.metas else {})}
        write_json_atomic(self.cfg.report or self.cfg.out / "report.json", report, indent=2)
        return report

    def record(
        self,
        sample: Sample,
        rsu: RsuFrame | None,
        stale: bool,
        ego_us: int,
        done: int,
        waited_ms: float,
        encode_ms: float,
        decode_ms: float,
    ) -> None:
        """Per-frame measurements; every time is wall-clock microseconds. The own camera's
        encoding (ego_bev) runs during the wait, so the stages overlap there."""
        frame_ms, behind_ms = frame_times(ego_us, self.last_done_us, done)
        self.last_done_us = done
        frame = {
            "token": sample.token,
            "compute_ms": encode_ms + decode_ms,
            "wait_ms": waited_ms,
            "frame_ms": frame_ms,
            "behind_ms": behind_ms,
            "used_rsu": rsu is not None,
            "stale": stale,
            "e2e_ms": (done - ego_us) / 1e3,
        }
        if rsu is not None:
            h = rsu.header
            frame.update(
                {
                    "e2e_ms": (done - h.capture_ts_us) / 1e3,
                    "feature_age_ms": (ego_us - h.capture_ts_us) / 1e3,
                    "stages": {
                        **{f"rsu_{k}": v for k, v in h.stages_ms.items()},
                        "link": (rsu.recv_us - h.send_ts_us) / 1e3,
                        "decode": rsu.decode_ms,
                        "wait": waited_ms,
                        "ego_bev": encode_ms,
                        "fuse_map": decode_ms,
                    },
                }
            )
            emulation = rsu.link_emulation_ms()
            if emulation is not None:
                frame["link_emulation"] = emulation
        self.frames.append(frame)


def acceptance_of(cfg: VehicleConfig) -> Acceptance | None:
    """What the vehicle fuses: what its trust store's keys sign, or with --allow-unsigned
    anything well-formed; neither is refused, so that no run is unsigned by accident."""
    if not cfg.use_rsu:
        return None
    if cfg.trust_store is not None:
        return Acceptance(load_trust_store(cfg.trust_store), cfg.region)
    if cfg.allow_unsigned:
        return Acceptance(None, cfg.region)
    raise ValueError("v2i vehicle: give --trust-store FILE (the RSU keys it trusts) or --allow-unsigned")


def run_vehicle(cfg: VehicleConfig) -> dict:
    """Run to the end of the drive (or SIGTERM: the report then covers the frames done)."""
    try:
        report = uvloop.run(cancel_on_sigterm(Vehicle(cfg).run()))
    except asyncio.CancelledError:
        print("stopped; partial report written", flush=True)
        return {}
    print(format_report(report))
    return report
