"""Shared fixtures: one small synthetic dataset generated once per test session; hypothesis profiles."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from shared.data.synthetic.config import GeneratorConfig, load_config
from shared.data.synthetic.generate import generate

# Property tests (tests/test_fuzz_*.py): the same examples on every run of `make test`, about 15 s
# in all; `pytest tests/test_fuzz_*.py --hypothesis-profile deep` searches afresh with 20x as many.
# No time limit per example (machines differ) and no example database left in the tree.
BOTH = {"deadline": None, "database": None, "suppress_health_check": [HealthCheck.too_slow]}
settings.register_profile("v2i", max_examples=100, derandomize=True, **BOTH)
settings.register_profile("deep", max_examples=2000, **BOTH)
settings.load_profile("v2i")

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
