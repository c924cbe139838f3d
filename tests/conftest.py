"""Shared fixtures: one small synthetic dataset generated once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from shared.data.synthetic.config import GeneratorConfig, load_config
from shared.data.synthetic.generate import generate

SMALL = {
    "intersections": 3,
    "val_intersections": 1,
    "train_samples": 6,
    "val_samples": 3,
    "frames_per_sequence": 3,
    "front_image": {"width": 96, "height": 64},
    "rsu_image": {"width": 96, "height": 64},
    "texture_m_per_px": 0.25,
}


def small_config(**overrides: object) -> GeneratorConfig:
    return load_config("tiny", **{**SMALL, **overrides})


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("small_ds")
    generate(small_config(), out, workers=1, progress=False)
    return out
