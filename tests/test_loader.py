"""Loading a dataset folder, and the one-line errors that name the bad file."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from pydantic import ValidationError

from shared.cli import main
from shared.data.format import DatasetError, ElementModel, PoseModel
from shared.data.loader import V2IDataset, validate_dataset
from shared.data.sample import Sample


@pytest.fixture
def dataset_copy(small_dataset: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(small_dataset, tmp_path / "ds"))


def first_sample_file(root: Path) -> Path:
    index = json.loads((root / "index.json").read_text())
    return root / index["samples"][0]["path"]


def test_loader_returns_typed_samples(small_dataset: Path) -> None:
    ds = V2IDataset(small_dataset, split="train")
    sample = ds[0]
    assert isinstance(sample, Sample)
    image = ds.load_image(sample.front)
    assert image.shape == (sample.front.camera.height, sample.front.camera.width, 3)
    # the front camera sits where its mount says, in the world
    world_from_cam = sample.front.camera.world_from_camera
    expected = sample.ego_pose @ sample.camera_from_ego.inverse()
    np.testing.assert_allclose(world_from_cam.as_matrix(), expected.as_matrix(), atol=1e-9)


def test_missing_index_and_folder(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="does not exist"):
        V2IDataset(tmp_path / "nope")
    with pytest.raises(DatasetError, match=r"index\.json: file is missing"):
        V2IDataset(tmp_path)


def test_unknown_split(small_dataset: Path) -> None:
    with pytest.raises(DatasetError, match="no samples in split 'test'"):
        V2IDataset(small_dataset, split="test")


def test_corrupt_json_names_the_file(dataset_copy: Path) -> None:
    path = first_sample_file(dataset_copy)
    path.write_text(path.read_text()[:40])
    with pytest.raises(DatasetError) as err:
        V2IDataset(dataset_copy)[0]
    assert str(path) in str(err.value) and "corrupt JSON" in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_field_names_the_field(dataset_copy: Path) -> None:
    path = first_sample_file(dataset_copy)
    data = json.loads(path.read_text())
    del data["front"]["intrinsics"]
    path.write_text(json.dumps(data))
    with pytest.raises(DatasetError, match=r"field 'front\.intrinsics'"):
        V2IDataset(dataset_copy)[0]


def test_impossible_calibration_names_file_and_camera(dataset_copy: Path) -> None:
    path = first_sample_file(dataset_copy)
    data = json.loads(path.read_text())
    data["roadside"][0]["intrinsics"][0][0] = -100.0
    path.write_text(json.dumps(data))
    with pytest.raises(DatasetError) as err:
        V2IDataset(dataset_copy)[0]
    msg = str(err.value)
    assert str(path) in msg and "rsu_cam0" in msg and "focal" in msg


def test_rotation_that_is_not_a_rotation(dataset_copy: Path) -> None:
    path = first_sample_file(dataset_copy)
    data = json.loads(path.read_text())
    data["front"]["camera_from_ego"]["rotation"][0] = [2.0, 0.0, 0.0]
    path.write_text(json.dumps(data))
    with pytest.raises(DatasetError, match="orthonormal"):
        V2IDataset(dataset_copy)[0]


def test_validate_reports_missing_and_broken_images(dataset_copy: Path) -> None:
    sample = V2IDataset(dataset_copy)[0]
    sample.front.image_path.unlink()
    broken = sample.roadside[0].view.image_path
    broken.write_bytes(b"not a jpeg")
    problems = validate_dataset(dataset_copy)
    assert any(str(sample.front.image_path) in p and "missing" in p for p in problems)
    assert any(str(broken) in p and "cannot be decoded" in p for p in problems)


def test_validate_reads_maps_and_the_index_and_refuses_nan(dataset_copy: Path) -> None:
    index = json.loads((dataset_copy / "index.json").read_text())
    first = index["intersections"][0]
    (dataset_copy / first["map"]).write_text("{not json")
    index["samples"].append(index["samples"][0])  # listed twice
    (dataset_copy / "index.json").write_text(json.dumps(index))
    sample_path = dataset_copy / index["samples"][1]["path"]
    sample = json.loads(sample_path.read_text())
    sample["gt"][0]["pts"][0][0] = float("nan")  # written by json.dumps as NaN
    sample_path.write_text(json.dumps(sample))
    problems = validate_dataset(dataset_copy, check_images=False)
    assert any(p.startswith(str(dataset_copy / first["map"])) and "corrupt JSON" in p for p in problems)
    token = index["samples"][0]["token"]
    assert f"{dataset_copy / 'index.json'}: sample token '{token}' listed more than once" in problems
    assert any(p.startswith(f"{sample_path}: field 'gt.0.pts.0.0'") for p in problems), problems


def test_cli_show_writes_a_picture(small_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "sample.png"
    assert main(["dataset", "show", str(small_dataset), "--index", "1", "--out", str(out)]) == 0
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > image.shape[0]


def test_cli_errors_are_one_line(small_dataset: Path, tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "shared.cli", "dataset", "show", str(small_dataset), "--index", "99"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "out of range" in result.stderr
    result = subprocess.run(
        [sys.executable, "-m", "shared.cli", "dataset", "generate", str(small_dataset), "--preset", "demo"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 2 and "--overwrite" in result.stderr
    assert validate_dataset(small_dataset) == [], "a refused run must not touch the existing dataset"


def test_elements_and_poses_are_checked_as_they_are_read() -> None:
    with pytest.raises(ValidationError, match=r"points mix \[x, y\] and \[x, y, z\]"):
        ElementModel(cls="divider", pts=[[0.0, 0.0], [1.0, 1.0, 0.0]])
    skewed = [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    with pytest.raises(ValidationError, match="rotation is not orthonormal"):
        PoseModel(rotation=skewed, translation=[0.0, 0.0, 0.0])
    with pytest.raises(ValidationError, match="finite number"):
        PoseModel(rotation=np.eye(3).tolist(), translation=[float("inf"), 0.0, 0.0])


def test_raw_images_normalize_on_the_device_to_exactly_what_the_loader_made(small_dataset: Path) -> None:
    """Training's loader carries uint8 images; to_device makes the same floats of them, and the
    RSU's padding slots stay zero."""
    from shared.model.config import NetworkConfig
    from shared.model.inputs import collate, encode
    from shared.training.data import to_device

    ds, cfg = V2IDataset(small_dataset), NetworkConfig()
    items = {raw: [] for raw in (False, True)}
    for i in range(3):
        s = ds[i]
        images = [ds.load_image(r.view) for r in s.roadside]
        for raw in items:
            items[raw].append(encode(s, ds.load_image(s.front), images, cfg, raw=raw))
    floats, raws = collate(items[False]), collate(items[True])
    assert raws["front"].dtype == torch.uint8 and raws["rsu_images"].nbytes * 4 == floats["rsu_images"].nbytes
    moved = to_device(raws, torch.device("cpu"))
    assert torch.equal(moved["front"], floats["front"]) and torch.equal(
        moved["rsu_images"], floats["rsu_images"]
    )
    assert not bool(raws["rsu_mask"].all())  # padding slots were there to stay zero
