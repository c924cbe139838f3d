"""Scenario validation: the cores a process is pinned to must be this machine's."""

from __future__ import annotations

import os

import pytest
from pydantic import ValidationError

from shared.launch import Scenario


def scenario(**pins: object) -> Scenario:
    vehicle = {"sequence": "s", "cpus": pins.pop("vehicle", None)}
    return Scenario(name="x", data="d", checkpoint="c", vehicles=[vehicle], **pins)


def test_pinned_cores_must_exist() -> None:
    core = min(os.sched_getaffinity(0))
    assert scenario(router_cpus=[core], vehicle=[core]).vehicles[0].cpus == [core]
    with pytest.raises(ValidationError, match=r"vehicles\[0\]\.cpus: core 4096 is not one of this machine's"):
        scenario(vehicle=[4096])
    with pytest.raises(ValidationError, match="router_cpus: core 4096"):
        scenario(router_cpus=[core, 4096])
