"""Which torch device a command runs on: --device, or CUDA where the machine has it."""

from __future__ import annotations

import torch


def pick_device(name: str | None = None) -> torch.device:
    """--device NAME ("cpu", "cuda", "cuda:N") or, without one, CUDA where present. Raises
    ValueError naming the option for a name torch does not know or a GPU this machine lacks."""
    if not name:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device '{name}': expected cpu, cuda or cuda:N") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"--device '{name}': expected cpu, cuda or cuda:N")
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"--device '{name}': this machine has no CUDA GPU (use cpu)")
        if device.index is not None and device.index >= count:
            raise ValueError(
                f"--device '{name}': this machine has {count} CUDA GPU(s), cuda:0 to cuda:{count - 1}"
            )
    return device
