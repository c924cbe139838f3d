"""`v2i dataset generate`: intersections -> drives -> rendered samples on disk.

Work is split by (intersection, drive) so both cores stay busy; every random draw comes
from a generator seeded by (seed, intersection, drive), so the output does not depend
on the number of workers or the order they finish in.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import shutil
from dataclasses import dataclass
from functools import cache, lru_cache
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from shared.data.format import (
    ElementModel,
    FrontCameraModel,
    GridModel,
    IndexFile,
    IntersectionModel,
    MapFile,
    PoseModel,
    RoadsideCameraModel,
    RsuModel,
    SampleFile,
    SampleRef,
)
from shared.data.synthetic.config import GeneratorConfig
from shared.data.synthetic.layout import Intersection, make_intersection
from shared.data.synthetic.render import GroundTexture, render_view, sample_look
from shared.data.synthetic.rigs import Rsu, front_camera, front_camera_mount, make_rsu
from shared.data.synthetic.traffic import make_ego, make_traffic
from shared.io import write_json_atomic
from shared.map_elements import clip_elements, transform_elements

FRAME_PERIOD_S = 0.1  # 10 Hz cameras
BASE_TIME_US = 1_700_000_000_000_000


@dataclass(frozen=True)
class DriveTask:
    config: GeneratorConfig
    out: Path
    index: int  # intersection number
    split: str
    drive: int
    frames: int


def intersection_id(index: int) -> str:
    return f"int{index:03d}"


def plan(config: GeneratorConfig) -> list[DriveTask]:
    """Which intersections are val (geographic split) and how many frames each drive makes."""
    rng = np.random.default_rng([config.seed, 0xC0FFEE])
    val = set(rng.choice(config.intersections, config.val_intersections, replace=False).tolist())
    splits = {"train": [i for i in range(config.intersections) if i not in val], "val": sorted(val)}
    totals = {"train": config.train_samples, "val": config.val_samples}
    tasks = []
    for split, members in splits.items():
        per, extra = divmod(totals[split], len(members))
        for rank, index in enumerate(members):
            count = per + (1 if rank < extra else 0)
            for drive in range(math.ceil(count / config.frames_per_sequence)):
                frames = min(config.frames_per_sequence, count - drive * config.frames_per_sequence)
                tasks.append(DriveTask(config, Path(), index, split, drive, frames))
    return tasks


@cache
def build_layout(config: GeneratorConfig, index: int) -> tuple[Intersection, Rsu]:
    """The static part of an intersection (layout and RSU rig), cached per worker."""
    rng = np.random.default_rng([config.seed, index, 1])
    inter = make_intersection(intersection_id(index), rng)
    return inter, make_rsu(inter, config.rsu_image.width, config.rsu_image.height, rng)


@lru_cache(maxsize=2)
def build_texture(config: GeneratorConfig, index: int) -> GroundTexture:
    """The painted ground (tens of MB, so only the last two are kept)."""
    inter, _ = build_layout(config, index)
    return GroundTexture(inter, config.texture_m_per_px, np.random.default_rng([config.seed, index, 3]))


def write_jpeg(path: Path, image: np.ndarray, quality: int) -> None:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError(f"{path}: JPEG encoding failed")
    path.write_bytes(buf.tobytes())


def run_drive(task: DriveTask) -> list[SampleRef]:
    """Render one ego drive through an intersection and write its samples."""
    cfg = task.config
    inter, rsu = build_layout(cfg, task.index)
    ground = build_texture(cfg, task.index)
    rng = np.random.default_rng([cfg.seed, task.index, 2, task.drive])
    ego = make_ego(inter, rng, cfg.ego_start_m)
    lo, hi = cfg.other_vehicles
    traffic = make_traffic(
        inter, ego, int(rng.integers(lo, hi + 1)), rng.random() < cfg.lead_truck_probability, rng
    )
    look = sample_look(rng)
    mount = front_camera_mount(rng)
    bev = cfg.bev
    drive_id = f"{inter.id}_d{task.drive:03d}"
    t0_us = BASE_TIME_US + task.index * 10**10 + task.drive * 10**8
    refs = []
    for frame in range(task.frames):
        t = frame * cfg.frame_stride * FRAME_PERIOD_S
        token = f"{drive_id}_f{frame:03d}"
        ego_pose = ego.pose_at(t)
        cam = front_camera(mount, ego_pose, cfg.front_image.width, cfg.front_image.height, cfg.front_hfov_deg)
        others = [(v, v.pose_at(t)) for v in traffic]
        front_name = f"images/{token}_front.jpg"
        write_jpeg(task.out / front_name, render_view(cam, ground, others, look, rng), cfg.jpeg_quality)

        # The RSU fires on its own 10 Hz clock: near, not at, the ego capture time.
        t_rsu = t + (rsu.phase_ms + rng.normal(0.0, 1.0)) / 1000.0
        scene_rsu = [(v, v.pose_at(t_rsu)) for v in traffic] + [(ego, ego.pose_at(t_rsu))]
        roadside = []
        for rc in rsu.cameras:
            name = f"images/{token}_{rc.name}.jpg"
            write_jpeg(
                task.out / name, render_view(rc.camera, ground, scene_rsu, look, rng), cfg.jpeg_quality
            )
            roadside.append(
                RoadsideCameraModel(
                    name=rc.name,
                    image=name,
                    rsu_id=rsu.rsu_id,
                    timestamp_us=t0_us + round((t_rsu + rsu.clock_offset_ms / 1000.0) * 1e6),
                    width=rc.camera.width,
                    height=rc.camera.height,
                    intrinsics=rc.camera.intrinsics.tolist(),
                    camera_from_world=PoseModel.of(rc.camera.camera_from_world),
                )
            )
        local = transform_elements(inter.elements, ego_pose.inverse())
        gt = clip_elements(local, bev.x_range, bev.y_range)
        sample = SampleFile(
            token=token,
            intersection=inter.id,
            sequence=drive_id,
            frame=frame,
            split=task.split,
            ego_pose=PoseModel.of(ego_pose),
            front=FrontCameraModel(
                name="front",
                image=front_name,
                timestamp_us=t0_us + round(t * 1e6),
                width=cam.width,
                height=cam.height,
                intrinsics=cam.intrinsics.tolist(),
                camera_from_ego=PoseModel.of(mount),
            ),
            roadside=roadside,
            gt=[ElementModel(**e.to_dict()) for e in gt],
        )
        path = f"samples/{token}.json"
        write_json_atomic(task.out / path, sample)
        refs.append(SampleRef(token=token, split=task.split, path=path))
    return refs


def write_maps(config: GeneratorConfig, out: Path, split_of: dict[int, str]) -> list[IntersectionModel]:
    models = []
    for index in sorted(split_of):
        inter, rsu = build_layout(config, index)
        path = f"maps/{inter.id}.json"
        elements = [ElementModel(**e.to_dict()) for e in inter.elements]
        write_json_atomic(out / path, MapFile(intersection=inter.id, elements=elements))
        rsu_model = RsuModel(
            rsu_id=rsu.rsu_id, grid=GridModel.of(rsu.grid), world_from_grid=PoseModel.of(rsu.world_from_grid)
        )
        models.append(IntersectionModel(id=inter.id, split=split_of[index], map=path, rsus=[rsu_model]))
    return models


def prepare_output(out: Path, overwrite: bool) -> None:
    """Refuse to mix with existing files unless asked; then clear only what we write."""
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise FileExistsError(
                f"{out}: output folder exists and is not empty (pass --overwrite to replace it)"
            )
        for sub in ("images", "samples", "maps"):
            shutil.rmtree(out / sub, ignore_errors=True)
        (out / "index.json").unlink(missing_ok=True)
    for sub in ("images", "samples", "maps"):
        (out / sub).mkdir(parents=True, exist_ok=True)


def generate(
    config: GeneratorConfig,
    out: Path,
    workers: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> IndexFile:
    """Write a full dataset to ``out``; index.json goes last, so a killed run leaves no index."""
    out = Path(out)
    prepare_output(out, overwrite)
    tasks = [DriveTask(t.config, out, t.index, t.split, t.drive, t.frames) for t in plan(config)]
    workers = workers or min(os.cpu_count() or 1, len(tasks))
    bar = tqdm(total=sum(t.frames for t in tasks), unit="sample", disable=not progress, desc="generate")
    refs: list[SampleRef] = []
    if workers == 1:
        results = map(run_drive, tasks)
        for batch in results:
            refs += batch
            bar.update(len(batch))
    else:
        with mp.get_context("spawn").Pool(workers) as pool:
            for batch in pool.imap(run_drive, tasks):
                refs += batch
                bar.update(len(batch))
    bar.close()
    split_of = {t.index: t.split for t in tasks}
    index = IndexFile(
        source="synthetic",
        generator={"config": config.model_dump(mode="json")},
        bev=GridModel.of(config.bev),
        intersections=write_maps(config, out, split_of),
        samples=refs,
    )
    write_json_atomic(out / "index.json", index)
    return index
