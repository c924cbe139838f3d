"""Tests for the ground detail (shared.model.ground_detail): pixels sampled on a finer ground grid."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from shared.geometry import BevGrid
from shared.model.config import network_preset
from shared.model.ground_detail import GroundDetail
from shared.model.v2i_hd import build_network
from tests.test_training import TINY_NETWORK
from tests.test_view_transforms import GRID, IMAGE_HW, calib, pole_camera

CHANNELS = 8


def full_res_blob(center_uv: np.ndarray, sigma: float = 1.0) -> torch.Tensor:
    """(H, W) blob peaking at input pixel center_uv (pixel (i, j) sits at (j + 0.5, i + 0.5))."""
    jj, ii = np.meshgrid(np.arange(IMAGE_HW[1]), np.arange(IMAGE_HW[0]))
    d2 = (jj + 0.5 - center_uv[0]) ** 2 + (ii + 0.5 - center_uv[1]) ** 2
    return torch.tensor(np.exp(-d2 / (2 * sigma**2)), dtype=torch.float32)


def test_a_ground_point_lands_in_its_fine_cell_not_only_its_bev_cell() -> None:
    detail = GroundDetail(CHANNELS, GRID, IMAGE_HW, width=4, oversample=2)
    assert detail.fine.shape == (2 * GRID.shape[0], 2 * GRID.shape[1])
    cam = pole_camera()
    point = np.array([10.25, 1.75])  # the front-right quarter of the 1 m cell centred on (10, 2)
    uv, visible = cam.project(np.array([*point, 0.0]))
    assert visible
    images = torch.zeros(1, 1, 3, *IMAGE_HW)
    images[0, 0, 0] = full_res_blob(uv)
    k, pose = calib(cam)
    fine = detail.sample(images, k, pose, torch.ones(1, 1, dtype=torch.bool))
    assert fine.shape == (1, 4, *detail.fine.shape)
    flat = int(fine[0, 0].flatten().argmax())
    expected = np.rint(detail.fine.metric_to_grid(point)).astype(int)
    assert (flat // fine.shape[-1], flat % fine.shape[-1]) == tuple(expected)
    assert fine[0, 1:3].abs().max() == 0  # the other colour channels stay dark
    seen = fine[0, 3]
    assert set(seen.unique().tolist()) == {0.0, 1.0}
    below = np.rint(detail.fine.metric_to_grid(np.array([0.0, 0.0]))).astype(int)
    assert seen[tuple(below)] == 0 and seen[tuple(expected)] == 1  # 8 m up, the foot of the pole is unseen


def test_padding_cameras_and_their_nan_pixels_are_ignored() -> None:
    detail = GroundDetail(CHANNELS, GRID, IMAGE_HW, width=4, oversample=2)
    cam = pole_camera()
    k, pose = calib(cam, cam)
    images = torch.rand(1, 2, 3, *IMAGE_HW)
    images[0, 1] = float("nan")
    both = detail.sample(images, k, pose, torch.tensor([[True, False]]))
    alone = detail.sample(images[:, :1], k[:, :1], pose[:, :1], torch.tensor([[True]]))
    assert torch.isfinite(both).all() and both[:, :3].abs().sum() > 0
    torch.testing.assert_close(both, alone)


def test_each_bev_cell_reads_exactly_its_own_block_of_fine_cells() -> None:
    o = 2
    detail = GroundDetail(CHANNELS, GRID, IMAGE_HW, width=4, oversample=o)
    hb, wb = GRID.shape
    fine = torch.as_tensor(detail.fine.cell_centers()).view(hb, o, wb, o, 2)
    torch.testing.assert_close(fine.mean(dim=(1, 3)), torch.as_tensor(GRID.cell_centers()))
    # the strided convolution: a change in one fine cell moves only the BEV cell it lies in
    stride = detail.cnn[1]
    x = torch.zeros(1, 4, *detail.fine.shape)
    base = stride(x)
    x[0, :, 7, 4] = 1.0  # fine (7, 4) lies in BEV cell (3, 2)
    changed = (stride(x) - base).abs().sum(dim=1)[0].nonzero().tolist()
    assert changed == [[3, 2]]


def test_a_grid_that_does_not_split_evenly_is_refused() -> None:
    odd = BevGrid(front=10.25, rear=0.0, left=5.0, right=5.0, resolution=0.5)
    with pytest.raises(ValueError, match="does not split into 2x finer cells"):
        GroundDetail(CHANNELS, odd, IMAGE_HW, width=4, oversample=2)


MODEL = TINY_NETWORK  # the small network of the training tests


def front_cameras(n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """n cameras 1.5 m above the ground looking along x, with random 64 x 96 images:
    images (1, n, 3, 64, 96), intrinsics (1, n, 3, 3), cam_from_grid (1, n, 4, 4), mask (1, n)."""
    k = torch.tensor([[80.0, 0, 48], [0, 80.0, 32], [0, 0, 1]]).expand(1, n, 3, 3)
    pose = torch.eye(4).expand(1, n, 4, 4).clone()
    pose[..., :3, :3] = torch.tensor([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])  # OpenCV axes, looking along x
    pose[..., 1, 3] = 1.5
    return torch.randn(1, n, 3, 64, 96), k, pose, torch.ones(1, n, dtype=torch.bool)


def test_a_network_grown_with_it_starts_out_computing_what_it_did() -> None:
    torch.manual_seed(0)
    plain = build_network(network_preset("tiny", MODEL)).eval()
    grown = build_network(network_preset("tiny", {**MODEL, "ground_detail": {"width": 8}})).eval()
    missing, unexpected = grown.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and {k.split(".")[0] for k in missing} == {"rsu_detail", "ego_detail"}
    images, k, pose, mask = front_cameras(2)
    with torch.no_grad():
        torch.testing.assert_close(
            grown.encode_rsu(images, k, pose, mask), plain.encode_rsu(images, k, pose, mask)
        )
        torch.testing.assert_close(
            grown.encode_ego(images[:, 0], k[:, 0], pose[:, 0]),
            plain.encode_ego(images[:, 0], k[:, 0], pose[:, 0]),
        )
        assert grown.ego_detail(images[:, :1], k[:, :1], pose[:, :1], mask[:, :1]).abs().max() == 0


def test_the_detail_runs_in_bf16_and_returns_fp32() -> None:
    torch.manual_seed(0)
    model = build_network(network_preset("tiny", {**MODEL, "ground_detail": {"width": 8}})).eval()
    torch.nn.init.normal_(model.ego_detail.out.weight, std=0.1)  # not the zero start, so the CNN counts
    images, k, pose, mask = front_cameras(1)
    with torch.no_grad():
        fp32 = model.dense(model.ego_detail, images, k, pose, mask)
        model.set_precision("bf16")
        bf16 = model.dense(model.ego_detail, images, k, pose, mask)
    assert fp32.abs().max() > 0 and bf16.dtype == torch.float32 and torch.isfinite(bf16).all()
    torch.testing.assert_close(bf16, fp32, atol=0.05 * float(fp32.abs().max()), rtol=0.05)


@pytest.mark.parametrize("native", [True, False])
def test_bf16_on_a_cpu_without_native_bf16_says_it_will_be_slow(
    native: bool, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # which CPU runs the suite decides the real answer; both answers are exercised here
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: native)
    model = build_network(network_preset("tiny", MODEL))
    model.set_precision("fp32")
    model.set_precision("bf16")
    err = capsys.readouterr().err
    if native:
        assert err == ""
    else:
        assert err.count("\n") == 1 and "bf16" in err and "--precision fp32" in err
