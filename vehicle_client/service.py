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

from shared.data.replay import ReplayClock, now_us
from shared.data.sample import Sample
from shared.io import write_json_atomic
from shared.metrics.chamfer_ap import FrameVectors, evaluate
from shared.metrics.report import build_report, format_report
from shared.model.inputs import front_inputs
from shared.model.predict import decode_predictions
from shared.node import load_node
from shared.transport.bridge import LatestSlot, LivelinessWatcher, Received, subscribe_latest
from shared.transport.keys import region_wildcard, rsu_of_key
from shared.transport.session import open_session
from vehicle_client.config import VehicleConfig
from vehicle_client.outputs import MapWriter
from vehicle_client.rsu_feed import RsuFeed, RsuFrame


class Vehicle:
    def __init__(self, cfg: VehicleConfig) -> None:
        self.cfg = cfg
        self.ds, self.sequence, self.samples, self.model = load_node(cfg)
        self.grid = self.model.cfg.ego_bev.to_grid()
        self.frames: list[dict] = []  # per-frame measurements for the report
        self.preds: list[FrameVectors] = []
        self.gts: list[FrameVectors] = []

    def infer(self, sample: Sample, rsu: RsuFrame | None) -> tuple[list, float]:
        """Front camera (+ RSU message) -> top-k map elements; runs in the worker thread."""
        start = time.perf_counter()
        x = front_inputs(sample, self.ds.load_image(sample.front), self.model.cfg)
        args = (x["front"][None], x["front_intrinsics"][None], x["cam_from_ego"][None])
        with torch.no_grad():
            if rsu is None:
                out = self.model(*args)[-1]
            else:
                world_from_grid = rsu.header.world_from_grid.to_pose()
                grid_from_ego = torch.from_numpy(
                    (world_from_grid.inverse() @ sample.ego_pose).as_matrix()
                ).float()
                message = torch.from_numpy(rsu.tensor)[None]
                out = self.model(*args, rsu_message=message, grid_from_ego=grid_from_ego[None])[-1]
        items = decode_predictions(out["pred_logits"], out["pred_points"], self.grid)[0]
        return items, (time.perf_counter() - start) * 1e3

    async def run(self) -> dict:
        cfg = self.cfg
        loop = asyncio.get_running_loop()
        worker = ThreadPoolExecutor(1)
        clock = ReplayClock(cfg.start_wall_us or now_us(), self.samples[0].timestamp_us, cfg.speed)
        writer = MapWriter(cfg.out, cfg.show_score)
        slot: LatestSlot[Received] = LatestSlot(loop)
        feed = RsuFeed(slot)
        session = open_session(cfg.zenoh_config, connect=cfg.connect)
        run_start = time.perf_counter()
        try:
            if cfg.use_rsu:
                subscriber = subscribe_latest(
                    session,
                    region_wildcard(cfg.region, "bev"),
                    loop,
                    slot,
                    key_fn=lambda item: rsu_of_key(item.key)[1],
                )
                alive = LivelinessWatcher(session, region_wildcard(cfg.region, "alive"), loop)
            for sample in self.samples:
                await clock.sleep_until(sample.timestamp_us)
                captured = now_us()
                rsu, stale = None, False
                ego_xy = sample.ego_pose.translation[:2]
                if cfg.use_rsu:
                    if cfg.sync == "sync":
                        await feed.wait_for_match(
                            sample.timestamp_us, cfg.match_window_ms, cfg.deadline_ms / 1e3, ego_xy
                        )
                    window = cfg.match_window_ms if cfg.sync == "sync" else None
                    alive_ids = {rsu_id for _, rsu_id in alive.alive_rsus()}
                    rsu, stale = feed.best(sample.timestamp_us, cfg.staleness_ms, window, ego_xy, alive_ids)
                waited_ms = (now_us() - captured) / 1e3
                items, compute_ms = await loop.run_in_executor(worker, self.infer, sample, rsu)
                done = now_us()
                self.record(sample, rsu, stale, captured, done, waited_ms, compute_ms, clock)
                writer.write(
                    sample.token, sample.timestamp_us, sample.ego_pose, items, self.rsu_info(rsu, sample)
                )
                self.preds.append(
                    FrameVectors(sample.token, [e for e, _ in items], np.array([s for _, s in items]))
                )
                self.gts.append(FrameVectors(sample.token, sample.gt))
            if cfg.use_rsu:
                subscriber.undeclare()
                alive.close()
        finally:
            session.close()
            worker.shutdown(wait=False)
            writer.close()
        accuracy = evaluate(self.preds, self.gts)
        report = build_report(
            self.frames,
            feed.received,
            feed.rejected,
            slot.dropped_stale,
            feed.bytes,
            time.perf_counter() - run_start,
            accuracy,
        )
        report.update({"sequence": self.sequence, "sync": cfg.sync, "use_rsu": cfg.use_rsu})
        write_json_atomic(cfg.report or cfg.out / "report.json", report, indent=2)
        return report

    @staticmethod
    def rsu_info(rsu: RsuFrame | None, sample: Sample) -> dict | None:
        if rsu is None:
            return None
        age = (sample.timestamp_us - rsu.header.capture_ts_us) / 1e3
        return {"rsu_id": rsu.header.rsu_id, "seq": rsu.header.seq, "age_ms": round(age, 1)}

    def record(
        self,
        sample: Sample,
        rsu: RsuFrame | None,
        stale: bool,
        captured: int,
        done: int,
        waited_ms: float,
        compute_ms: float,
        clock: ReplayClock,
    ) -> None:
        frame = {
            "token": sample.token,
            "compute_ms": compute_ms,
            "wait_ms": waited_ms,
            "frame_ms": (done - captured) / 1e3,
            "used_rsu": rsu is not None,
            "stale": stale,
        }
        if rsu is not None:
            h = rsu.header
            rsu_capture_wall = clock.wall_us(h.capture_ts_us)
            frame.update(
                {
                    "e2e_ms": (done - rsu_capture_wall) / 1e3,
                    "feature_age_ms": (sample.timestamp_us - h.capture_ts_us) / 1e3,
                    "stages": {
                        **{f"rsu_{k}": v for k, v in h.stages_ms.items()},
                        "link": (rsu.recv_us - h.send_ts_us) / 1e3,
                        "decode": rsu.decode_ms,
                        "fuse_map": compute_ms,
                    },
                }
            )
        else:
            frame["e2e_ms"] = (done - captured) / 1e3
        self.frames.append(frame)


def run_vehicle(cfg: VehicleConfig) -> dict:
    report = uvloop.run(Vehicle(cfg).run())
    print(format_report(report))
    return report
