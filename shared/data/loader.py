"""Read a dataset folder (docs/DATASET.md) into typed samples, and validate it."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from shared.data.format import DatasetError, IndexFile, MapFile, SampleFile, camera_of, read_model
from shared.data.sample import CameraView, RoadsideView, RsuGrid, Sample
from shared.geometry import BevGrid
from shared.map_elements import MapElement


class V2IDataset:
    """Samples of one dataset folder, optionally restricted to a split ("train" / "val").

    >>> ds = V2IDataset("data/tiny", split="val")
    >>> sample = ds[0]; image = ds.load_image(sample.front)
    """

    def __init__(self, root: str | Path, split: str | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            what = (
                "is a file, not a dataset folder" if self.root.exists() else "dataset folder does not exist"
            )
            raise DatasetError(f"{self.root}: {what}")
        self.index: IndexFile = read_model(self.root / "index.json", IndexFile)
        self.bev: BevGrid = self.index.bev.to_grid()
        self.rsu_grids: dict[str, list[RsuGrid]] = {
            inter.id: [RsuGrid(r.rsu_id, r.grid.to_grid(), r.world_from_grid.to_pose()) for r in inter.rsus]
            for inter in self.index.intersections
        }
        self.refs = [r for r in self.index.samples if split is None or r.split == split]
        self._maps: dict[str, list[MapElement]] = {}
        if split is not None and not self.refs:
            splits = sorted({r.split for r in self.index.samples})
            raise DatasetError(f"{self.root / 'index.json'}: no samples in split '{split}' (has {splits})")

    def __len__(self) -> int:
        return len(self.refs)

    def __iter__(self) -> Iterator[Sample]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, i: int) -> Sample:
        path = self.root / self.refs[i].path
        return self._to_sample(read_model(path, SampleFile), path)

    def _to_sample(self, f: SampleFile, path: Path) -> Sample:
        ego_pose = f.ego_pose.to_pose()
        camera_from_ego = f.front.camera_from_ego.to_pose()
        front = CameraView(
            f.front.name,
            self.root / f.front.image,
            camera_of(f.front, camera_from_ego @ ego_pose.inverse()),
            f.front.timestamp_us,
        )
        roadside = [
            RoadsideView(
                c.rsu_id,
                CameraView(
                    c.name, self.root / c.image, camera_of(c, c.camera_from_world.to_pose()), c.timestamp_us
                ),
            )
            for c in f.roadside
        ]
        for view in [front] + [r.view for r in roadside]:
            problems = view.camera.problems()
            if problems:
                raise DatasetError(f"{path}: camera '{view.name}': impossible calibration: {problems[0]}")
        return Sample(
            token=f.token,
            intersection=f.intersection,
            sequence=f.sequence,
            frame=f.frame,
            split=f.split,
            ego_pose=ego_pose,
            camera_from_ego=camera_from_ego,
            front=front,
            roadside=roadside,
            rsu_grids=self.rsu_grids.get(f.intersection, []),
            bev=self.bev,
            gt=[e.to_element() for e in f.gt],
        )

    def world_map(self, intersection: str) -> list[MapElement]:
        """The intersection's whole vector map in world coordinates (read once, then cached)."""
        if intersection not in self._maps:
            inter = next((i for i in self.index.intersections if i.id == intersection), None)
            if inter is None:
                raise DatasetError(f"{self.root / 'index.json'}: no intersection '{intersection}'")
            elements = read_model(self.root / inter.map, MapFile).elements
            self._maps[intersection] = [e.to_element() for e in elements]
        return self._maps[intersection]

    @staticmethod
    def load_image(view: CameraView) -> np.ndarray:
        """(H, W, 3) uint8 BGR image; DatasetError naming the file if missing or undecodable."""
        return load_image(view.image_path, (view.camera.height, view.camera.width))


def load_image(path: Path, expected_hw: tuple[int, int] | None = None) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: image file is missing")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{path}: image cannot be decoded (expected a JPEG or PNG)")
    if expected_hw is not None and image.shape[:2] != tuple(expected_hw):
        raise DatasetError(
            f"{path}: image is {image.shape[1]}x{image.shape[0]}, "
            f"calibration says {expected_hw[1]}x{expected_hw[0]}"
        )
    return image


def validate_dataset(root: str | Path, check_images: bool = True) -> list[str]:
    """Every problem found in a dataset folder, one line each (empty list: the dataset is sound)."""
    try:
        ds = V2IDataset(root)
    except DatasetError as exc:
        return [str(exc)]
    problems = []
    index = ds.root / "index.json"
    for inter in ds.index.intersections:
        if not (ds.root / inter.map).is_file():
            problems.append(f"{ds.root / inter.map}: map file of intersection '{inter.id}' is missing")
            continue
        try:
            ds.world_map(inter.id)
        except DatasetError as exc:
            problems.append(str(exc))
    for what, values in (("token", [r.token for r in ds.refs]), ("path", [r.path for r in ds.refs])):
        repeated = [v for v, n in Counter(values).items() if n > 1]
        if repeated:
            problems.append(f"{index}: sample {what} '{repeated[0]}' listed more than once")
    known = {inter.id for inter in ds.index.intersections}
    for i in range(len(ds)):
        try:
            sample = ds[i]
        except DatasetError as exc:
            problems.append(str(exc))
            continue
        if sample.intersection not in known:
            problems.append(
                f"{ds.root / ds.refs[i].path}: intersection '{sample.intersection}' is not in {index}"
            )
        if check_images:
            for view in [sample.front] + [r.view for r in sample.roadside]:
                try:
                    ds.load_image(view)
                except DatasetError as exc:
                    problems.append(str(exc))
    return problems
