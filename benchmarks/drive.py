"""The drive the system benchmark replays: one 16-frame sequence of a freshly generated dataset.

Both bench_system (the running system over Zenoh) and bench_codec --drive (the same frames
scored offline, codec by codec) use it, so their numbers are about the same frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from shared.checkpoint import load_pipeline
from shared.data.loader import V2IDataset
from shared.data.replay import default_sequence, sequence_samples
from shared.data.synthetic.config import load_config
from shared.data.synthetic.generate import generate
from shared.model.inputs import rsu_inputs

SEQUENCE = "int000_d000"  # the first train sequence: every frame of it is new to the shipped files


def make_drive(out: Path, frames: int = 16) -> Path:
    """Generate the drive's dataset into ``out`` (the demo preset, seed 303); its first ``frames``
    train samples are ``SEQUENCE``."""
    cfg = load_config(
        "demo", seed=303, frames_per_sequence=frames, train_samples=3 * frames, val_samples=frames
    )
    generate(cfg, out, progress=False)
    return out


def make_pass(out: Path, frames: int, stride: int) -> tuple[Path, str]:
    """A drive through an unseen intersection (the demo preset, seed 303) from 45 m before its
    centre, ``frames`` frames of every ``stride``-th 10 Hz capture: (dataset, its drive)."""
    settings = {"frames_per_sequence": frames, "frame_stride": stride}
    settings.update(train_samples=1, val_samples=frames)
    generate(load_config("demo", seed=303, ego_start_m=(45.0, 45.0), **settings), out, progress=False)
    return out, default_sequence(V2IDataset(out))


def rsu_tensors(data: Path, checkpoint: Path) -> list[np.ndarray]:
    """The RSU messages of ``SEQUENCE`` as the RSU's network makes them, (C' + 1, Hr, Wr) float32
    each, before the codec."""
    ds = V2IDataset(data)
    network = load_pipeline(checkpoint)[0].network
    out = []
    for sample in sequence_samples(ds, SEQUENCE):
        views = [r.view for r in sample.roadside]
        images = [ds.load_image(v) for v in views]
        x = rsu_inputs(views, images, sample.rsu_grids[0].world_from_grid, network.cfg)
        names = ("rsu_images", "rsu_intrinsics", "rsu_cam_from_grid", "rsu_mask")
        with torch.no_grad():
            out.append(network.encode_rsu(*(x[k][None] for k in names))[0].numpy().astype(np.float32))
    return out
