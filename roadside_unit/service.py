"""`v2i rsu`: replay one intersection's roadside cameras, run the roadside half of the model,
encode and publish BEV messages over Zenoh through an emulated radio link; every
``tile_every_s`` also its ground tile (shared/pipeline/ground_tile.py), through the same link.

The loop runs on asyncio (uvloop); the network and the codec run off the loop in one worker
thread, so the Zenoh callbacks (meta queries) are never blocked by inference.
"""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor
from functools import cached_property

import numpy as np
import torch
import uvloop
import zenoh

from roadside_unit.config import RsuConfig
from shared.checkpoint import require_rsu_half, rsu_half_id
from shared.data.format import DatasetError
from shared.data.replay import ReplayClock, cancel_on_sigterm, now_us
from shared.data.sample import Sample
from shared.io import write_json_atomic
from shared.metrics.report import percentiles
from shared.model.inputs import rsu_inputs
from shared.node import load_node
from shared.pipeline.ground_tile import TileRenderer, tile_grid
from shared.transport.bridge import declare_alive, serve_queryable
from shared.transport.keys import alive_key, bev_key, heartbeat_key, meta_key, tile_key
from shared.transport.link import LinkSender, get_profile
from shared.transport.session import block_qos, deploy_config, open_session
from shared.wire import (
    BevHeader,
    CameraSpec,
    GridSpec,
    HeartbeatHeader,
    MetaHeader,
    PoseSpec,
    TileHeader,
    WireError,
    encode_message,
    encode_tensor,
    encode_tile,
)
from shared.wire.signing import load_signer


class Rsu:
    def __init__(self, cfg: RsuConfig) -> None:
        self.cfg = cfg
        self.signer = load_signer(cfg.key) if cfg.key is not None else None  # before the model loads
        self.ds, self.sequence, self.samples, pipeline, ckpt = load_node(cfg)
        self.network = pipeline.network  # the RSU runs the roadside half only
        require_rsu_half(ckpt, "run on an RSU")
        self.model_id = rsu_half_id(ckpt)  # the meta names it: vehicles fuse only their own model's
        first = self.samples[0]
        if not first.roadside or not first.rsu_grids:
            raise ValueError(f"{cfg.data}: sequence '{self.sequence}' has no roadside cameras")
        self.grid_info = first.rsu_grids[0]
        self.rsu_id = cfg.rsu_id or self.grid_info.rsu_id
        self.grid = GridSpec.of(self.network.cfg.rsu_bev.to_grid())
        self.world_from_grid = PoseSpec.of(self.grid_info.world_from_grid)
        self.stats: dict[str, list[float] | int] = {
            "load_ms": [],
            "encode_ms": [],
            "codec_ms": [],
            "bytes": [],
            "handover_ms": [],  # encoded (worker thread) -> handed to the link (loop)
            "link_late_ms": [],  # emulated departure (end of serialization) -> publish started
            "publish_ms": [],  # the Zenoh put
            "tile_ms": [],  # rendering the ground tile and its PNG
            "tile_bytes": [],
        }
        self.encoded_us = 0
        # per camera frame: handed to the link, lost by its radio model, dropped for its backlog,
        # skipped as unreadable; what the link then published comes from its sender (tally)
        self.counts = {"scheduled": 0, "lost_on_link": 0, "dropped_backlog": 0, "frame_errors": 0}
        self.state, self.last_seq = "starting", 0  # what the heartbeat says: see heartbeats()
        self.beats = 0
        self.first_sent_us: int | None = None
        # the ground tile: its cells (None: no tiles), its renderer, when the last one was captured
        tile_m = cfg.tile_m or ckpt.heads.tile_m
        rsu_grid = self.network.cfg.rsu_bev.to_grid()
        self.tile_grid = tile_grid(rsu_grid, tile_m) if tile_m > 0 and cfg.tile_every_s > 0 else None
        self.renderer: TileRenderer | None = None
        # camera time, not wall time: at --speed 0 no wall time passes between frames
        self.last_tile_us: int | None = None
        self.tiles = {"tiles_scheduled": 0, "tiles_lost_on_link": 0, "tiles_unrendered": 0}

    def meta_bytes(self) -> bytes:
        cams = [
            CameraSpec(
                name=r.view.name,
                width=r.view.camera.width,
                height=r.view.camera.height,
                intrinsics=r.view.camera.intrinsics.tolist(),
                camera_from_world=PoseSpec.of(r.view.camera.camera_from_world),
            )
            for r in self.samples[0].roadside
        ]
        header = MetaHeader(
            rsu_id=self.rsu_id,
            region=self.cfg.region,
            grid=self.grid,
            world_from_grid=self.world_from_grid,
            cameras=cams,
            model_id=self.model_id,
            codec=self.cfg.codec,
            rate_hz=round(1.0 / self.period_s, 3) if self.period_s > 0 else 10.0,  # 10: V2X's usual
        )
        return encode_message("meta", header, signer=self.signer)

    def encode_frame(
        self, sample: Sample, seq: int, capture_wall_us: int
    ) -> tuple[BevHeader, bytes, dict[str, torch.Tensor]]:
        """Cameras -> model -> codec -> (header without its send time, payload, the cameras'
        inputs, which the ground tile is rendered from); worker thread."""
        t0 = time.perf_counter()
        views = [r.view for r in sample.roadside]
        images = [self.ds.load_image(v) for v in views]
        x = rsu_inputs(views, images, self.grid_info.world_from_grid, self.network.cfg)
        t1 = time.perf_counter()
        with torch.no_grad():
            message = self.network.encode_rsu(
                *(x[k][None] for k in ("rsu_images", "rsu_intrinsics", "rsu_cam_from_grid", "rsu_mask"))
            )
        tensor = message[0].numpy().astype(np.float32)  # (C' + 1, Hr, Wr)
        t2 = time.perf_counter()
        payload, spec = encode_tensor(tensor, self.cfg.codec)
        t3 = time.perf_counter()
        stages = {"load": (t1 - t0) * 1e3, "encode": (t2 - t1) * 1e3, "codec": (t3 - t2) * 1e3}
        for name, ms in stages.items():
            self.stats[f"{name}_ms"].append(round(ms, 3))
        header = BevHeader(
            rsu_id=self.rsu_id,
            seq=seq,
            capture_ts_us=capture_wall_us,
            send_ts_us=0,  # stamped by the loop as it hands the message to the link: see message()
            grid=self.grid,
            world_from_grid=self.world_from_grid,
            codec=spec,
            shape=list(tensor.shape),
            stages_ms=stages,
        )
        self.encoded_us = now_us()
        return header, payload, x

    def tile_due(self, capture_us: int) -> bool:
        """Whether the frame captured at ``capture_us`` (camera time) sends a tile."""
        every_us = self.cfg.tile_every_s * 1e6
        last = self.last_tile_us
        return self.tile_grid is not None and (last is None or capture_us - last >= every_us)

    def encode_tile(self, x: dict[str, torch.Tensor], seq: int, capture_wall_us: int) -> bytes:
        """The cameras' inputs (``rsu_inputs``) -> one ``tile`` message; worker thread. The
        renderer is built once, and again only if the calibration changes."""
        assert self.tile_grid is not None
        start = time.perf_counter()
        calibration = (x["rsu_intrinsics"], x["rsu_cam_from_grid"], x["rsu_mask"])
        if self.renderer is None or not self.renderer.matches(*calibration):
            self.renderer = TileRenderer(*calibration, self.tile_grid, self.network.cfg.rsu_input_size)
        payload = encode_tile(self.renderer(x["rsu_images"]).numpy())
        header = TileHeader(
            rsu_id=self.rsu_id,
            seq=seq,
            capture_ts_us=capture_wall_us,
            grid=GridSpec.of(self.tile_grid),
            world_from_grid=self.world_from_grid,
        )
        data = encode_message("tile", header, payload, signer=self.signer)
        self.stats["tile_ms"].append(round((time.perf_counter() - start) * 1e3, 3))
        self.stats["tile_bytes"].append(len(data))
        return data

    async def send_tile(
        self,
        sender: LinkSender,
        publisher: zenoh.Publisher,
        worker: ThreadPoolExecutor,
        x: dict[str, torch.Tensor],
        frame: BevHeader,
        capture_us: int,
    ) -> None:
        """The tile of the frame ``x`` and ``frame`` describe (captured at ``capture_us``, camera
        time), through the same radio link as the BEV messages: the tile takes its share of it."""
        self.last_tile_us = capture_us
        loop = asyncio.get_running_loop()
        try:
            data = await loop.run_in_executor(worker, self.encode_tile, x, frame.seq, frame.capture_ts_us)
        except Exception as exc:  # a tile is an extra: its failure must never stop the BEV stream
            self.tiles["tiles_unrendered"] += 1
            print(f"tile of frame {frame.seq} not sent: {str(exc).splitlines()[0]}", flush=True)
            return
        delivered = await sender.send(
            data, lambda payload, stamp: publisher.put(payload, attachment=stamp), tag="tile"
        )
        self.tiles["tiles_scheduled" if delivered is not None else "tiles_lost_on_link"] += 1

    def message(self, header: BevHeader, payload: bytes) -> bytes:
        """The envelope, stamped now: the link stage the vehicle measures (recv - send) then
        holds the link and the transport only, not the worker-to-loop hand-over."""
        send_us = now_us()
        if self.first_sent_us is None:
            self.first_sent_us = send_us
        self.stats["handover_ms"].append((send_us - self.encoded_us) / 1e3)
        header = header.model_copy(update={"send_ts_us": send_us})
        data = encode_message("bev", header, payload, signer=self.signer)
        self.stats["bytes"].append(len(data))
        return data

    async def run(self) -> None:
        cfg = self.cfg
        loop = asyncio.get_running_loop()
        worker = ThreadPoolExecutor(1)
        clock = ReplayClock(cfg.start_wall_us or now_us(), self.samples[0].timestamp_us, cfg.speed)
        meta = self.meta_bytes()  # served as is to every query
        profile = get_profile(cfg.link)
        if cfg.link_loss is not None:
            profile = profile.model_copy(update={"loss": cfg.link_loss})
        sender = LinkSender.for_profile(profile, seed=cfg.seed)
        session = open_session(cfg.zenoh_config or deploy_config("rsu"), connect=cfg.connect)
        handles: list = []
        beating: asyncio.Task | None = None
        try:
            pub = session.declare_publisher(bev_key(cfg.region, self.rsu_id), **block_qos())
            beat = session.declare_publisher(heartbeat_key(cfg.region, self.rsu_id))
            tiles = session.declare_publisher(tile_key(cfg.region, self.rsu_id), **block_qos())
            handles.append(serve_queryable(session, meta_key(cfg.region, self.rsu_id), lambda _params: meta))
            handles.append(declare_alive(session, alive_key(cfg.region, self.rsu_id)))
            beating = asyncio.create_task(self.heartbeats(beat, sender))
            # seq counts this process's frames from 0: a restarted RSU starts again from 0
            for seq, sample in enumerate(self.missed_before_start(clock)):
                capture = sample.roadside[0].view.timestamp_us
                await clock.sleep_until(capture)
                self.last_seq = seq
                if self.blacked_out(capture):
                    self.counts["lost_on_link"] += 1
                    continue
                if sender.backlog_s() > self.period_s:  # rate control at the source: the link is behind
                    self.counts["dropped_backlog"] += 1
                    self.state = "backlog"
                    continue
                try:
                    header, payload, x = await loop.run_in_executor(
                        worker, self.encode_frame, sample, seq, clock.wall_us(capture)
                    )
                    data = self.message(header, payload)
                except (DatasetError, ValueError, WireError) as exc:  # a bad frame is skipped, not fatal
                    self.counts["frame_errors"] += 1
                    self.state = "frame_error"
                    print(f"frame {seq} skipped: {str(exc).splitlines()[0]}", flush=True)
                    continue
                delivered = await sender.send(data, lambda payload, stamp: pub.put(payload, attachment=stamp))
                self.counts["scheduled" if delivered is not None else "lost_on_link"] += 1
                self.state = "ok"
                if self.tile_due(capture):  # after the frame's BEV: it never waits for a tile
                    await self.send_tile(sender, tiles, worker, x, header, capture)
            await sender.drain()
        finally:
            if beating is not None:
                beating.cancel()
                self.state = "stopped"  # the last word: a monitor need not wait out a missed beat
                try:
                    self.send_heartbeat(beat, sender)
                except zenoh.ZError as exc:  # the session may be what failed; it must not mask that
                    print(f"last heartbeat not sent: {exc}", flush=True)
            self.stats["link_late_ms"] = [t * 1e3 for t in sender.late_s]
            self.stats["publish_ms"] = [t * 1e3 for t in sender.publish_s]
            await sender.aclose()
            for handle in reversed(handles):
                handle.undeclare()
            session.close()
            worker.shutdown(wait=False)
            counts = self.tally(sender)
            self.write_stats(counts)
            print(
                f"{self.rsu_id}: {counts['published']} of {len(self.samples)} frames published "
                f"({counts['lost_on_link']} lost on the link, {counts['dropped_backlog']} dropped for its "
                f"backlog, {counts['frame_errors']} unreadable)",
                flush=True,
            )

    def missed_before_start(self, clock: ReplayClock) -> list[Sample]:
        """The frames still to come: those captured more than a period before this process was
        up (one restarted in a running replay) were never seen, as a camera's would not be."""
        now, period_us = now_us(), self.period_s * 1e6
        later = [s for s in self.samples if clock.wall_us(s.roadside[0].view.timestamp_us) >= now - period_us]
        self.counts["missed_before_start"] = len(self.samples) - len(later)
        return later

    def blacked_out(self, capture_us: int) -> bool:
        """Whether a frame captured at ``capture_us`` falls in the link's --blackout window."""
        if self.cfg.blackout is None:
            return False
        start_s, duration_s = self.cfg.blackout
        drive_s = (capture_us - self.samples[0].roadside[0].view.timestamp_us) / 1e6
        return start_s <= drive_s < start_s + duration_s

    async def heartbeats(self, beat: zenoh.Publisher, sender: LinkSender) -> None:
        """Every ``heartbeat_s`` from the session's start, frames or not: the RSU's state (starting;
        ok; frame_error or backlog when its latest frame was skipped), that frame's seq and its
        counts. A stalled camera or a link that cannot keep up then shows as such, not as silence."""
        while True:
            self.send_heartbeat(beat, sender)
            await asyncio.sleep(self.cfg.heartbeat_s)

    def send_heartbeat(self, beat: zenoh.Publisher, sender: LinkSender) -> None:
        stats = {k: float(v) for k, v in self.tally(sender).items()}
        status = HeartbeatHeader(
            rsu_id=self.rsu_id, seq=self.last_seq, ts_us=now_us(), status=self.state, stats=stats
        )
        beat.put(encode_message("heartbeat", status, signer=self.signer))
        self.beats += 1

    @cached_property
    def period_s(self) -> float:
        """Replayed frame period (seconds of wall time) the link must keep up with."""
        ts = [s.roadside[0].view.timestamp_us for s in self.samples]
        period = (ts[-1] - ts[0]) / 1e6 / max(len(ts) - 1, 1) if len(ts) > 1 else 0.1
        return period / self.cfg.speed if self.cfg.speed > 0 else period

    def tally(self, sender: LinkSender) -> dict[str, int]:
        """The frame counts, and what became of the scheduled ones: published (the Zenoh put
        returned), publish_errors (it raised), unsent (still queued, or discarded at a stop)."""
        done = {"published": sender.published_by["bev"], "publish_errors": sender.errors_by["bev"]}
        tiles = {
            **self.tiles,
            "tiles_published": sender.published_by["tile"],
            "tiles_publish_errors": sender.errors_by["tile"],
        }
        return {**self.counts, **done, "unsent": self.counts["scheduled"] - sum(done.values()), **tiles}

    def write_stats(self, counts: dict[str, int]) -> None:
        """The run's counts (``tally``) and stage timings, to ``cfg.stats`` if asked for."""
        if self.cfg.stats is None:
            return
        summary = {
            "rsu_id": self.rsu_id,
            "sequence": self.sequence,
            "frames": len(self.samples),
            "heartbeats": self.beats,
            "first_sent_us": self.first_sent_us,  # when its first BEV message left (wall clock)
            **counts,
        }
        for key in (
            "load_ms",
            "encode_ms",
            "codec_ms",
            "bytes",
            "handover_ms",
            "link_late_ms",
            "publish_ms",
            "tile_ms",
            "tile_bytes",
        ):
            summary[key] = percentiles(list(self.stats[key]))
        write_json_atomic(self.cfg.stats, summary, indent=2)


def run_rsu(cfg: RsuConfig) -> None:
    """Replay the drive (SIGTERM stops it cleanly: token withdrawn, session closed, stats written)."""
    try:
        uvloop.run(cancel_on_sigterm(Rsu(cfg).run()))
    except asyncio.CancelledError:
        print("stopped", flush=True)
