"""Projecting grid-frame points into cameras: what every perspective-view -> BEV transform needs."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

MIN_DEPTH_M = 0.1


def lift_to_heights(xy: Tensor, heights: tuple[float, ...] = (0.0,)) -> Tensor:
    """(L, 2) grid-frame cell centres -> (Z * L, 3) points: every centre at every height, height-major."""
    zs = torch.tensor(heights, dtype=xy.dtype, device=xy.device)
    xyz = torch.cat([xy.expand(len(zs), -1, -1), zs[:, None, None].expand(-1, len(xy), 1)], dim=-1)
    return xyz.reshape(-1, 3)


def sanitize_cameras(intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Replace the calibration of padding cameras with identities.

    intrinsics (B, N, 3, 3), cam_from_grid (B, N, 4, 4), cam_mask (B, N) bool. Padding cameras
    may carry zeros or NaN; identities keep the arithmetic (and matrix inverses) finite. Their
    contribution is masked out afterwards anyway.
    """
    keep = cam_mask[..., None, None].to(torch.bool)
    eye3 = torch.eye(3, dtype=intrinsics.dtype, device=intrinsics.device)
    eye4 = torch.eye(4, dtype=cam_from_grid.dtype, device=cam_from_grid.device)
    return torch.where(keep, intrinsics, eye3), torch.where(keep, cam_from_grid, eye4)


def project_points(
    points: Tensor,
    intrinsics: Tensor,
    cam_from_grid: Tensor,
    image_size: tuple[int, int],
    cam_mask: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Grid-frame points -> input-image pixels in every camera.

    points (P, 3) metric (x, y, z) in the grid frame; intrinsics (B, N, 3, 3) for the input image;
    cam_from_grid (B, N, 4, 4); image_size (H, W); cam_mask (B, N) bool, False for padding cameras,
    which then see nothing. Returns (uv (B, N, P, 2) pixels, valid (B, N, P) bool: a real camera,
    depth > MIN_DEPTH_M and the pixel inside [0, W) x [0, H)). Invalid pixels are finite and far
    outside the image.
    """
    h, w = image_size
    rot, trans = cam_from_grid[..., :3, :3], cam_from_grid[..., :3, 3]
    # matmul, not einsum: the same products, and a third faster for the refiners' many points
    cam = points @ rot.transpose(-1, -2) + trans[:, :, None, :]  # (B, N, P, 3)
    pix = cam @ intrinsics.transpose(-1, -2)  # (B, N, P, 3)
    depth = cam[..., 2]
    in_front = depth > MIN_DEPTH_M
    uv = pix[..., :2] / depth.clamp(min=MIN_DEPTH_M)[..., None]
    u, v = uv[..., 0], uv[..., 1]
    valid = in_front & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    if cam_mask is not None:
        valid = valid & cam_mask[:, :, None].to(torch.bool)
    uv = torch.where(valid[..., None], uv, torch.full_like(uv, -1.0e4))  # far outside: samples zeros
    return uv, valid


def to_sample_grid(uv: Tensor, image_size: tuple[int, int]) -> Tensor:
    """(..., 2) input-image pixels -> grid_sample coordinates (align_corners=False).

    The feature map covers the same extent as the image, so this serves every stride.
    """
    h, w = image_size
    scale = torch.tensor([2.0 / w, 2.0 / h], dtype=uv.dtype, device=uv.device)
    return uv * scale - 1.0


def sample_cameras(
    feats: Tensor,
    points: Tensor,
    intrinsics: Tensor,
    cam_from_grid: Tensor,
    cam_mask: Tensor,
    image_size: tuple[int, int],
) -> tuple[Tensor, Tensor]:
    """Bilinear samples of every camera's features at grid-frame points, summed over the cameras.

    feats (B, N, C, Hf, Wf) at any stride of the (H, W) = image_size input; points (P, 3) metric
    grid-frame (x, y, z); intrinsics (B, N, 3, 3); cam_from_grid (B, N, 4, 4); cam_mask (B, N) bool.
    Returns (sum (B, C, P) over the cameras that see each point, count (B, P) of those cameras).
    """
    b, n, c, hf, wf = feats.shape
    cam_mask = cam_mask.to(device=feats.device, dtype=torch.bool)
    with torch.autocast(device_type=feats.device.type, enabled=False):  # geometry in fp32
        k, pose = sanitize_cameras(intrinsics.float(), cam_from_grid.float(), cam_mask)
        uv, valid = project_points(points, k, pose, image_size, cam_mask)  # (B, N, P, 2)
    # Every unseen point (padding camera included) sits far outside the image, where grid_sample
    # with zero padding reads no feature at all: it samples 0 even from a padding camera's NaN
    # features, so the (B, N, C, P) result needs no mask of its own.
    coords = to_sample_grid(uv, image_size).to(feats.dtype)
    sampled = F.grid_sample(
        feats.reshape(b * n, c, hf, wf),
        coords.reshape(b * n, 1, -1, 2),
        mode="bilinear",
        padding_mode="zeros",
        align_corners=False,
    ).view(b, n, c, -1)  # (B, N, C, P)
    return sampled.sum(dim=1), valid.sum(dim=1)
