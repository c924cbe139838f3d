"""Inverse perspective mapping (IPM): the simplest perspective-view -> BEV transform.

Every BEV cell centre is placed on the ground plane (z = 0, or a few fixed heights), projected
into every camera with its calibration, and the image features are bilinearly sampled there.
The samples are averaged over the cameras (and heights) that see the cell, and a small conv
block refines the result. No learned geometry: it is exact for flat ground and smears
anything that stands above it along the camera rays.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from shared.geometry import BevGrid
from shared.model.blocks import conv_bn_relu
from shared.model.projection import lift_to_heights, sample_cameras


class IPMTransform(nn.Module):
    """Inverse perspective mapping of image features onto the BEV grid.

    channels: C of the image features (and of the output); grid: the BEV grid; image_size:
    (H, W) of the input images the intrinsics refer to; feat_stride: H / Hf; heights: z (m) of
    the planes the cells are lifted to, averaged (default: the ground only).
    """

    def __init__(
        self,
        channels: int,
        grid: BevGrid,
        image_size: tuple[int, int],
        feat_stride: int,
        heights: Sequence[float] = (0.0,),
    ) -> None:
        super().__init__()
        if len(heights) == 0:
            raise ValueError("IPMTransform needs at least one height")
        self.channels, self.grid = channels, grid
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.feat_stride = int(feat_stride)
        self.heights = tuple(float(z) for z in heights)
        centers = torch.as_tensor(grid.cell_centers(), dtype=torch.float32)  # (Hb, Wb, 2)
        self.register_buffer("cell_centers", centers, persistent=False)
        self.refine = conv_bn_relu(channels)

    def sample_points(self) -> Tensor:
        """(Z * Hb * Wb, 3) grid-frame points: every cell centre at every height, height-major."""
        return lift_to_heights(self.cell_centers.reshape(-1, 2), self.heights)

    def sample(self, feats: Tensor, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor) -> Tensor:
        """The raw IPM BEV before refinement: (B, C, Hb, Wb), mean over seeing cameras and heights.

        Arguments as in forward. Cells that no camera sees at any height are zero.
        """
        b, c = feats.shape[0], feats.shape[2]
        hb, wb = self.grid.shape
        z = len(self.heights)
        total, count = sample_cameras(
            feats, self.sample_points(), intrinsics, cam_from_grid, cam_mask, self.image_size
        )
        total = total.view(b, c, z, hb * wb).sum(dim=2)  # (B, C, L)
        count = count.view(b, z, hb * wb).sum(dim=1).clamp(min=1).to(total.dtype)  # (B, L)
        return (total / count[:, None, :]).view(b, c, hb, wb)

    def forward(self, feats: Tensor, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor) -> Tensor:
        """feats (B, N, C, Hf, Wf): image features of N cameras, Hf = H/feat_stride, Wf = W/feat_stride;
        intrinsics (B, N, 3, 3): K for the input image pixels (H, W) = image_size;
        cam_from_grid (B, N, 4, 4): OpenCV camera from the BEV grid frame (x forward, y left, z up);
        cam_mask (B, N) bool: which cameras exist.
        Returns (B, C, Hb, Wb), (Hb, Wb) = grid.shape, row 0 the front edge, col 0 the left edge."""
        return self.refine(self.sample(feats, intrinsics, cam_from_grid, cam_mask))
