"""--device: a name torch does not know, or a GPU the machine lacks, is one line naming the option."""

from __future__ import annotations

import pytest
import torch

from shared.training.device import pick_device


def test_cpu_and_the_default_are_accepted() -> None:
    assert pick_device("cpu") == torch.device("cpu")
    assert pick_device(None).type == ("cuda" if torch.cuda.is_available() else "cpu")


@pytest.mark.parametrize("name, says", [("bogus", "expected cpu, cuda or cuda:N"), ("mps", "expected cpu")])
def test_unknown_devices_are_refused(name: str, says: str) -> None:
    with pytest.raises(ValueError, match=f"--device '{name}': {says}"):
        pick_device(name)


def test_a_gpu_the_machine_lacks_is_refused() -> None:
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    with pytest.raises(ValueError, match=f"--device 'cuda:{count}': this machine has"):
        pick_device(f"cuda:{count}")
