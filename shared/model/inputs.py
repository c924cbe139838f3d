"""Samples -> the tensors the network takes, and GT -> the targets the criterion takes.

Images are resized to the model's input size (intrinsics scaled to match) and normalized
with the ImageNet statistics torchvision's ResNets expect. RSU cameras are padded to
``max_rsu_cameras`` with a mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from shared.data.sample import CameraView, Sample
from shared.geometry import BevGrid, Pose
from shared.map_elements import CLASSES, MapElement, clip_elements, transform_elements
from shared.model.config import NetworkConfig

MEAN = np.array([0.485, 0.456, 0.406], np.float32) * 255
STD = np.array([0.229, 0.224, 0.225], np.float32) * 255


def image_tensor(image_bgr: np.ndarray, size_hw: tuple[int, int], raw: bool = False) -> Tensor:
    """(H0, W0, 3) uint8 BGR -> (3, H, W) float normalized RGB; raw: (3, H, W) uint8 RGB, which
    ``normalized`` turns into the same floats later (on the GPU, a quarter of the bytes moved)."""
    h, w = size_hw
    rgb = cv2.cvtColor(cv2.resize(image_bgr, (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
    if raw:
        return torch.from_numpy(rgb.transpose(2, 0, 1).copy())
    return torch.from_numpy(((rgb.astype(np.float32) - MEAN) / STD).transpose(2, 0, 1).copy())


def normalized(images: Tensor) -> Tensor:
    """Raw images (..., 3, H, W) uint8 -> what ``image_tensor`` makes of them: the same float32
    operations, on whatever device they are."""
    mean = torch.from_numpy(MEAN).to(images.device)[:, None, None]
    std = torch.from_numpy(STD).to(images.device)[:, None, None]
    return (images.float() - mean) / std


def scaled_intrinsics(view: CameraView, size_hw: tuple[int, int]) -> np.ndarray:
    h, w = size_hw
    k = view.camera.intrinsics.copy()
    k[0] *= w / view.camera.width
    k[1] *= h / view.camera.height
    return k


def upsampling_note(sample: Sample, cfg: NetworkConfig, rsu: bool = True) -> str | None:
    """One line naming the cameras (the RSU's too if ``rsu``) whose images are smaller than the
    input the model expects: they are upsampled, which a checkpoint trained on sharper images
    sees as blur. None if none."""
    sides = [("front", sample.front, cfg.image_size)]
    sides += [(r.view.name, r.view, cfg.rsu_input_size) for r in sample.roadside if rsu]
    small = sorted(
        {
            f"{name} {v.camera.width}x{v.camera.height} -> {w}x{h}"
            for name, v, (h, w) in sides
            if v.camera.width < w or v.camera.height < h
        }
    )
    return f"note: images upsampled to the model's input: {', '.join(small)}" if small else None


def targets_of(gt: list[MapElement], grid: BevGrid, num_points: int) -> dict[str, Tensor]:
    """GT elements (ego frame) -> labels (G,), points (G, Nv, 2) normalized to [0, 1], closed (G,)."""
    gt = clip_elements(gt, grid.x_range, grid.y_range)  # the model's range may be smaller than the data's
    pts = [np.clip(grid.normalize(e.resampled(num_points)), 0.0, 1.0) for e in gt]
    return {
        "bev_mask": torch.from_numpy(rasterize(gt, grid)),
        "labels": torch.tensor([e.cls.index for e in gt], dtype=torch.long),
        "points": torch.tensor(np.array(pts), dtype=torch.float32).reshape(len(gt), num_points, 2),
        "closed": torch.tensor([e.closed for e in gt], dtype=torch.bool),
    }


SHIFT = 2  # OpenCV fixed-point drawing: 2 bits of sub-cell precision


def subpixels(element: MapElement, grid: BevGrid) -> np.ndarray:
    """An element's vertices as OpenCV fixed-point (col, row) pixels of ``grid`` (shift SHIFT)."""
    # metric_to_grid and OpenCV agree: integer coordinates are cell (pixel) centres
    rc = grid.metric_to_grid(element.points[:, :2])  # continuous (row, col)
    return np.round(rc[:, ::-1] * (1 << SHIFT)).astype(np.int32)


def rasterize(elements: list[MapElement], grid: BevGrid) -> np.ndarray:
    """(K, H, W) float32: 1 on the cells each class's lines cross (crossings by their outline)."""
    h, w = grid.shape
    mask = np.zeros((len(CLASSES), h, w), np.uint8)
    for e in elements:
        cv2.polylines(mask[e.cls.index], [subpixels(e, grid)], e.closed, 1, 1, cv2.LINE_8, shift=SHIFT)
    return mask.astype(np.float32)


def rsu_map(world_map: list[MapElement], grid: BevGrid, world_from_grid: Pose) -> list[MapElement]:
    """An intersection's map elements (world frame) in an RSU grid's frame, clipped to the grid."""
    in_grid = transform_elements(world_map, world_from_grid.inverse())
    return clip_elements(in_grid, grid.x_range, grid.y_range)


def rsu_line_masks(world_map: list[MapElement], grid: BevGrid, world_from_grid: Pose) -> np.ndarray:
    """(K, H, W) float32 over the RSU grid: each class's lines, as ``rasterize`` draws them.

    The target of the auxiliary line head on the RSU's decompressed BEV: it teaches the RSU half
    the whole intersection at once, not only the part inside the ego grid of the moment.
    """
    return rasterize(rsu_map(world_map, grid, world_from_grid), grid)


def relevance_mask(world_map: list[MapElement], grid: BevGrid, world_from_grid: Pose) -> np.ndarray:
    """(H, W) float32 over the RSU grid: 1 on and next to map elements (crossings filled).

    The target of the RSU's confidence channel, so that the codec's sparsification
    (send only confident cells) keeps the cells the map is made of.
    """
    inside = rsu_map(world_map, grid, world_from_grid)
    lines = rasterize(inside, grid).max(axis=0).astype(np.uint8)
    for e in inside:
        if e.closed:
            cv2.fillPoly(lines, [subpixels(e, grid)], 1, cv2.LINE_8, shift=SHIFT)
    return cv2.dilate(lines, np.ones((3, 3), np.uint8)).astype(np.float32)


@dataclass
class Encoded:
    """One sample as tensors; ``collate`` stacks a list of them into a batch dict."""

    front: Tensor  # (3, H, W)
    front_intrinsics: Tensor  # (3, 3)
    cam_from_ego: Tensor  # (4, 4)
    rsu_images: Tensor  # (Nr, 3, Hi, Wi), padded; (Hi, Wi) = cfg.rsu_input_size
    rsu_intrinsics: Tensor  # (Nr, 3, 3)
    rsu_cam_from_grid: Tensor  # (Nr, 4, 4)
    rsu_mask: Tensor  # (Nr,) bool
    grid_from_ego: Tensor  # (4, 4)
    rsu_present: bool
    target: dict[str, Tensor]
    token: str


def front_inputs(
    sample: Sample, image: np.ndarray, cfg: NetworkConfig, raw: bool = False
) -> dict[str, Tensor]:
    """The vehicle's own camera: front (3, H, W), front_intrinsics (3, 3), cam_from_ego (4, 4);
    raw: the image as uint8 (``image_tensor``)."""
    return {
        "front": image_tensor(image, cfg.image_size, raw),
        "front_intrinsics": torch.from_numpy(scaled_intrinsics(sample.front, cfg.image_size)).float(),
        "cam_from_ego": torch.from_numpy(sample.camera_from_ego.as_matrix()).float(),
    }


def rsu_inputs(
    views: list[CameraView],
    images: list[np.ndarray],
    world_from_grid: Pose | None,
    cfg: NetworkConfig,
    raw: bool = False,
) -> dict[str, Tensor]:
    """Roadside cameras, padded to max_rsu_cameras: rsu_images (Nr, 3, Hi, Wi) with (Hi, Wi) =
    cfg.rsu_input_size (raw: uint8, ``image_tensor``), rsu_intrinsics (Nr, 3, 3),
    rsu_cam_from_grid (Nr, 4, 4), rsu_mask (Nr,) bool."""
    n_max, size = cfg.max_rsu_cameras, cfg.rsu_input_size
    h, w = size
    out = {
        "rsu_images": torch.zeros(n_max, 3, h, w, dtype=torch.uint8 if raw else torch.float32),
        "rsu_intrinsics": torch.eye(3).repeat(n_max, 1, 1),
        "rsu_cam_from_grid": torch.eye(4).repeat(n_max, 1, 1),
        "rsu_mask": torch.zeros(n_max, dtype=torch.bool),
    }
    if world_from_grid is None:
        return out
    for i, (view, image) in enumerate(list(zip(views, images, strict=True))[:n_max]):
        out["rsu_images"][i] = image_tensor(image, size, raw)
        out["rsu_intrinsics"][i] = torch.from_numpy(scaled_intrinsics(view, size)).float()
        cam_from_grid = view.camera.camera_from_world @ world_from_grid
        out["rsu_cam_from_grid"][i] = torch.from_numpy(cam_from_grid.as_matrix()).float()
        out["rsu_mask"][i] = True
    return out


def encode(
    sample: Sample,
    front_image: np.ndarray,
    rsu_images: list[np.ndarray],
    cfg: NetworkConfig,
    rsu_views: list[CameraView] | None = None,
    rsu_relevance: np.ndarray | None = None,
    rsu_lines: np.ndarray | None = None,
    raw: bool = False,
) -> Encoded:
    """rsu_views: the roadside views to use (default: the sample's own; a delayed run passes older ones).
    raw: the images as uint8, for ``normalized`` on the device (training's loader).
    rsu_relevance: the RSU grid's relevance_mask (Hr, Wr), the target of the RSU confidence
    (target["rsu_relevance"]; zeros without it). rsu_lines: its rsu_line_masks (K, Hr, Wr), the
    target of the RSU line head (target["rsu_lines"], only when given: a network without the head
    carries no such target)."""
    views = [r.view for r in sample.roadside] if rsu_views is None else rsu_views
    world_from_grid = sample.rsu_grids[0].world_from_grid if sample.rsu_grids else None
    rsu = rsu_inputs(views, rsu_images, world_from_grid, cfg, raw)
    target = targets_of(sample.gt, cfg.ego_bev.to_grid(), cfg.decoder.points)
    if rsu_relevance is None:
        rsu_relevance = np.zeros(cfg.rsu_bev.to_grid().shape, np.float32)
    target["rsu_relevance"] = torch.from_numpy(rsu_relevance)
    if rsu_lines is not None:
        target["rsu_lines"] = torch.from_numpy(rsu_lines)
    grid_from_ego = (
        (world_from_grid.inverse() @ sample.ego_pose).as_matrix() if world_from_grid else np.eye(4)
    )
    return Encoded(
        **front_inputs(sample, front_image, cfg, raw),
        **rsu,
        grid_from_ego=torch.from_numpy(grid_from_ego).float(),
        rsu_present=bool(rsu["rsu_mask"].any()),
        target=target,
        token=sample.token,
    )


BATCH_TENSORS = (
    "front",
    "front_intrinsics",
    "cam_from_ego",
    "rsu_images",
    "rsu_intrinsics",
    "rsu_cam_from_grid",
    "rsu_mask",
    "grid_from_ego",
)


def collate(items: list[Encoded]) -> dict:
    """Stack encoded samples; targets stay a list (each has its own number of elements)."""
    stack = {name: torch.stack([getattr(it, name) for it in items]) for name in BATCH_TENSORS}
    stack["rsu_present"] = torch.tensor([it.rsu_present for it in items])
    stack["targets"] = [it.target for it in items]
    stack["tokens"] = [it.token for it in items]
    return stack
