"""The drive the system benchmark replays: one 16-frame sequence of a freshly generated dataset.

Both bench_system (the running system over Zenoh) and bench_codec --drive (the same frames
scored offline, codec by codec) use it, so their numbers are about the same frames.
"""

from __future__ import annotations

from pathlib import Path

from shared.data.synthetic.config import load_config
from shared.data.synthetic.generate import generate

SEQUENCE = "int000_d000"  # the first train sequence: every frame of it is new to the shipped files


def make_drive(out: Path, frames: int = 16) -> Path:
    """Generate the drive's dataset into ``out`` (the demo preset, seed 303); its first ``frames``
    train samples are ``SEQUENCE``."""
    cfg = load_config(
        "demo", seed=303, frames_per_sequence=frames, train_samples=3 * frames, val_samples=frames
    )
    generate(cfg, out, progress=False)
    return out
