"""Replaying a recorded drive in real time: which samples, and when each one "happens".

Both the RSU and the vehicle replay the same sequence (one drive through one
intersection). A shared wall-clock start (``start_wall_us``) maps sensor time to wall time:
wall(t) = start_wall_us + (t - t0) / speed, with t0 the first ego capture of the sequence.
Roadside clocks in the data may be a few ms off the ego clock, as in real V2X.
"""

from __future__ import annotations

import asyncio
import signal
import time
from collections.abc import Coroutine
from dataclasses import dataclass
from typing import Any, TypeVar

from shared.data.format import DatasetError
from shared.data.loader import V2IDataset
from shared.data.sample import Sample


def now_us() -> int:
    return time.time_ns() // 1000


def sequence_samples(ds: V2IDataset, sequence: str) -> list[Sample]:
    """The samples of one drive, in capture order."""
    picked = sorted((s for s in ds if s.sequence == sequence), key=lambda s: s.timestamp_us)
    if not picked:
        check_sequences(ds, [sequence])  # raises, naming drives the data has
    return picked


def default_sequence(ds: V2IDataset) -> str:
    """The first drive of the val split in the dataset's index order, else the first of any split:
    a replay scores its maps, and a train drive may be one the checkpoint learned."""
    order = sorted(range(len(ds)), key=lambda i: ds.refs[i].split != "val")  # stable: index order
    if not order:
        raise DatasetError(f"{ds.root}: no samples to replay")
    return ds[order[0]].sequence


def check_sequences(ds: V2IDataset, wanted: list[str]) -> None:
    """DatasetError naming the first of ``wanted`` that has no samples, and some that do. A sample
    file that cannot be read is passed over here: the process replaying it reports it."""
    have = set()
    for i in range(len(ds)):
        try:
            have.add(ds[i].sequence)
        except DatasetError:
            continue
    for sequence in wanted:
        if sequence not in have:
            raise DatasetError(f"{ds.root}: no samples in sequence '{sequence}' (e.g. {sorted(have)[:8]})")


@dataclass(frozen=True)
class ReplayClock:
    """Maps sensor time to wall time for a replay; speed 0 means as fast as possible, each frame
    captured when it is read (so its time stamp, like a camera's, is the time it was taken: a
    receiver checks every message's age against its own clock)."""

    start_wall_us: int
    t0_sensor_us: int
    speed: float = 1.0

    def wall_us(self, sensor_us: int) -> int:
        if self.speed <= 0:
            return max(self.start_wall_us, now_us())
        return self.start_wall_us + int((sensor_us - self.t0_sensor_us) / self.speed)

    async def sleep_until(self, sensor_us: int) -> None:
        delay = (self.wall_us(sensor_us) - now_us()) / 1e6
        if delay > 0:
            await asyncio.sleep(delay)


T = TypeVar("T")


async def cancel_on_sigterm(main: Coroutine[Any, Any, T]) -> T:
    """Run ``main``; SIGTERM (how the launcher stops a process) cancels it, so its ``finally``
    blocks close sessions and write what was measured. Returns main's result, or raises
    CancelledError after the cleanup if it was stopped."""
    task = asyncio.ensure_future(main)
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, task.cancel)
    return await task
