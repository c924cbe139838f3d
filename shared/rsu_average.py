"""RSU feature averaging: the roadside unit sends the mean of its last K messages.

An RSU looks at one static intersection from a fixed pole. Between its frames only the traffic
moves: a car that hides a crossing in one frame has moved on a few frames later, and each
frame's features carry their own noise, while the markings never move. The message's grid is
fixed in the intersection's world frame, so its cells line up from frame to frame without any
warp, and the mean of the last K messages (the compressed features and the confidence logit,
cell by cell) keeps what stays. Only earlier frames are used, so the RSU runs it live, at the
cost of K message buffers and one mean; the message keeps its shape, and the vehicle's
network reads it as it reads a single frame's. Off by default (K = 1): the paper sends each
frame's own features.
"""

from __future__ import annotations

from collections import deque

import torch
from torch import Tensor


class RsuAverage:
    """``average(drive, frame, message)`` for each RSU frame in capture order -> the mean of the
    last ``frames`` messages of that drive. A new drive (another replayed sequence) starts afresh."""

    def __init__(self, frames: int) -> None:
        if frames < 1:
            raise ValueError(f"RSU average: frames must be >= 1, got {frames}")
        self.frames = frames
        self.past: deque[Tensor] = deque(maxlen=frames)
        self.drive: str | None = None
        self.last_frame = -1

    def __call__(self, drive: str, frame: int, message: Tensor) -> Tensor:
        """message (C' + 1, Hr, Wr) of ``drive``'s frame ``frame`` -> (C' + 1, Hr, Wr)."""
        if drive != self.drive:
            self.past.clear()
            self.drive, self.last_frame = drive, -1
        if frame <= self.last_frame:
            raise ValueError(
                f"RSU average: drive {drive} frame {frame} came after frame {self.last_frame}; "
                "expected each drive's frames in capture order"
            )
        self.last_frame = frame
        self.past.append(message)
        if len(self.past) == 1:
            return message
        return torch.stack(tuple(self.past)).mean(0)
