"""The network: shapes, the vehicle-only path, the RSU warp and fusion, projection, precision."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from shared.geometry import BevGrid, PinholeCamera, Pose
from shared.geometry.bev import warp_grid
from shared.geometry.pose import camera_from_body_mount
from shared.model.backbone import Backbone
from shared.model.bev_encoder import BevEncoder
from shared.model.config import network_preset
from shared.model.fusion import RsuWarp, UncertaintyFusion
from shared.model.projection import project_points
from shared.model.v2i_hd import build_network
from shared.training.config import TrainConfig, load_run_config
from shared.training.train import build_optimizer

SMALL = {
    "image_size": (64, 96),
    "ego_bev": {"front": 30, "rear": 30, "left": 15, "right": 15, "resolution": 2.0},
    "rsu_bev": {"front": 40, "rear": 40, "left": 40, "right": 40, "resolution": 4.0},
    "backbone": {"channels": 32},
    "decoder": {"instances": 6, "points": 5, "layers": 2, "ffn": 64},
}


def small_cfg(**extra: object):
    return network_preset("tiny", {**SMALL, **extra})


def inputs(b: int = 2, n: int = 3):
    front_cam = camera_from_body_mount(Pose.from_xyz_ypr(1.6, 0.0, 1.5, 0.0, 0.03))
    rsu_cam = camera_from_body_mount(Pose.from_xyz_ypr(-15.0, 5.0, 8.0, -0.3, 0.5))
    k = torch.tensor([[60.0, 0, 48], [0, 60.0, 32], [0, 0, 1]])
    return {
        "front": torch.randn(b, 3, 64, 96),
        "front_intrinsics": k.expand(b, 3, 3).clone(),
        "cam_from_ego": torch.tensor(front_cam.as_matrix(), dtype=torch.float32).expand(b, 4, 4).clone(),
        "rsu_images": torch.randn(b, n, 3, 64, 96),
        "rsu_intrinsics": k.expand(b, n, 3, 3).clone(),
        "rsu_cam_from_grid": torch.tensor(rsu_cam.as_matrix(), dtype=torch.float32)
        .expand(b, n, 4, 4)
        .clone(),
        "rsu_mask": torch.tensor([[True] * n, [True] + [False] * (n - 1)])[:b],
        "grid_from_ego": torch.tensor(Pose.planar(-10.0, 3.0, 0.2).as_matrix(), dtype=torch.float32).expand(
            b, 4, 4
        ),
    }


@pytest.mark.parametrize("kind", ["gkt", "ipm", "lss"])
@pytest.mark.parametrize("attn", ["decoupled", "vanilla"])
def test_forward_shapes_and_gradients(kind: str, attn: str) -> None:
    cfg = small_cfg(view_transform={"kind": kind}, decoder={**SMALL["decoder"], "self_attn": attn})
    model = build_network(cfg)
    x = inputs()
    message = model.encode_rsu(x["rsu_images"], x["rsu_intrinsics"], x["rsu_cam_from_grid"], x["rsu_mask"])
    assert message.shape == (2, cfg.bottleneck_channels + 1, 20, 20)
    outs = model(x["front"], x["front_intrinsics"], x["cam_from_ego"], message, x["grid_from_ego"])
    assert len(outs) == 2
    assert outs[-1]["pred_logits"].shape == (2, 6, 3)
    pts = outs[-1]["pred_points"]
    assert pts.shape == (2, 6, 5, 2) and bool(((pts >= 0) & (pts <= 1)).all())
    assert outs[-1]["bev_seg"].shape == (2, 3, 30, 15)
    (outs[-1]["pred_logits"].sum() + pts.sum()).backward()
    assert model.backbone.mix[0].weight.grad is not None and model.compressor.squeeze.weight.grad is not None


def test_rsu_cameras_may_run_at_their_own_input_size() -> None:
    cfg = small_cfg(view_transform={"kind": "ipm"}, rsu_image_size=(128, 192))
    model = build_network(cfg)
    assert model.rsu_view.image_size == (128, 192) and model.ego_view.image_size == (64, 96)
    x = inputs()
    big = torch.nn.functional.interpolate(x["rsu_images"].flatten(0, 1), size=(128, 192)).unflatten(0, (2, 3))
    k2 = x["rsu_intrinsics"].clone()
    k2[..., :2, :] *= 2.0  # the same cameras at twice the pixels
    message = model.encode_rsu(big, k2, x["rsu_cam_from_grid"], x["rsu_mask"])
    assert message.shape == (2, cfg.bottleneck_channels + 1, 20, 20)
    outs = model(x["front"], x["front_intrinsics"], x["cam_from_ego"], message, x["grid_from_ego"])
    assert outs[-1]["pred_points"].shape == (2, 6, 5, 2)


@pytest.mark.parametrize("kind", ["gkt", "ipm", "lss"])
def test_padding_cameras_skip_the_backbone_and_change_nothing(kind: str) -> None:
    model = build_network(small_cfg(view_transform={"kind": kind}, ground_detail={"width": 8})).eval()
    x = inputs()  # item 0 has 3 cameras, item 1 one camera and two padding ones
    seen: list[int] = []
    model.backbone.register_forward_hook(lambda _m, args, _out: seen.append(args[0].shape[0]))
    rsu = (x["rsu_images"], x["rsu_intrinsics"], x["rsu_cam_from_grid"], x["rsu_mask"])
    with torch.no_grad():
        message = model.encode_rsu(*rsu)
        assert seen == [4]  # 3 + 1 real cameras, not 2 x 3
        # what the full batch gives, padding cameras included: the same message
        every = model.backbone(x["rsu_images"].flatten(0, 1)).unflatten(0, (2, 3))
        bev = model.rsu_view(every, *rsu[1:]) + model.rsu_detail(*rsu)
        torch.testing.assert_close(message, model.compressor(bev))
        assert float(message[1].abs().sum()) > 0


def ramp_features(hf: int, wf: int, channels: int) -> torch.Tensor:
    """(1, 1, C, Hf, Wf) features holding each cell centre's normalized image position (u, v)."""
    feats = torch.zeros(1, 1, channels, hf, wf)
    feats[0, 0, 0] = ((torch.arange(wf) + 0.5) / wf).expand(hf, wf)
    feats[0, 0, 1] = ((torch.arange(hf) + 0.5) / hf)[:, None].expand(hf, wf)
    return feats


def test_rsu_view_samples_the_same_ground_point_at_either_input_size() -> None:
    small_cfg_, big_cfg = (
        small_cfg(view_transform={"kind": "ipm"}, rsu_image_size=s) for s in (None, (128, 192))
    )
    small_view, big_view = build_network(small_cfg_).rsu_view, build_network(big_cfg).rsu_view
    x = inputs(b=1, n=1)
    k, pose, mask = x["rsu_intrinsics"], x["rsu_cam_from_grid"], torch.ones(1, 1, dtype=torch.bool)
    k2 = k.clone()
    k2[..., :2, :] *= 2.0  # the same camera at twice the pixels
    c = small_cfg_.backbone.channels
    small = small_view.sample(ramp_features(8, 12, c), k, pose, mask)[0, :2]  # stride 8 of 64 x 96
    big = big_view.sample(ramp_features(16, 24, c), k2, pose, mask)[0, :2]  # stride 8 of 128 x 192
    # compare where the ground point falls away from the small map's border (zero padding blends
    # in there): both views then read its image position u / W, v / H
    uv, seen = project_points(small_view.sample_points(), k, pose, (64, 96))
    pos = (uv[0, 0] / torch.tensor([96.0, 64.0])).T.reshape(2, *small.shape[1:])
    inside = seen[0, 0].reshape(small.shape[1:]) & (pos[0] > 1 / 12) & (pos[0] < 11 / 12)
    inside &= (pos[1] > 1 / 8) & (pos[1] < 7 / 8)
    torch.testing.assert_close(small[:, inside], pos[:, inside], atol=1e-4, rtol=0)
    assert inside.sum() > 20
    torch.testing.assert_close(big[:, inside], small[:, inside], atol=1e-4, rtol=0)


def test_absent_rsu_equals_vehicle_only() -> None:
    """The same model serves both: a message marked absent changes nothing."""
    torch.manual_seed(0)
    model = build_network(small_cfg()).eval()
    x = inputs()
    with torch.no_grad():
        alone = model(x["front"], x["front_intrinsics"], x["cam_from_ego"])
        message = torch.randn(2, model.cfg.bottleneck_channels + 1, 20, 20)
        absent = model(
            x["front"],
            x["front_intrinsics"],
            x["cam_from_ego"],
            message,
            x["grid_from_ego"],
            rsu_present=torch.tensor([False, False]),
        )
        present = model(x["front"], x["front_intrinsics"], x["cam_from_ego"], message, x["grid_from_ego"])
    for key in ("pred_points", "pred_logits"):
        torch.testing.assert_close(alone[-1][key], absent[-1][key])
    # (points start at the reference points by construction; class logits already read the BEV)
    assert not torch.allclose(alone[-1]["pred_logits"], present[-1]["pred_logits"])


def test_outputs_carry_what_the_class_head_reads_and_the_fused_bev() -> None:
    """The rescorer's network features (shared/pipeline/rescorer.py) are the real tensors: each
    layer's instance_features are what its class head scores, and bev is what the line head reads."""
    torch.manual_seed(0)
    model = build_network(small_cfg()).eval()
    x = inputs()
    with torch.no_grad():
        out = model(x["front"], x["front_intrinsics"], x["cam_from_ego"])
        for layer, head in zip(out, model.decoder.cls_heads, strict=True):
            torch.testing.assert_close(head(layer["instance_features"]), layer["pred_logits"])
        torch.testing.assert_close(model.seg_head(out[-1]["bev"]), out[-1]["bev_seg"])
    assert out[-1]["bev"].shape[1] == model.cfg.backbone.channels


def test_rsu_warp_puts_world_features_where_the_ego_sees_them() -> None:
    ego, rsu = BevGrid(resolution=1.0), BevGrid(20, 20, 20, 20, 1.0)
    world_from_grid = Pose.planar(100.0, 50.0, 0.0)
    world_from_ego = Pose.planar(90.0, 45.0, np.pi / 2)  # heading +y
    target_world = world_from_ego.transform_points(np.array([10.5, 2.5]))  # ego (10.5, 2.5): a cell centre
    rc = np.round(rsu.metric_to_grid(world_from_grid.inverse().transform_points(target_world))).astype(int)
    feats = torch.zeros(1, 1, *rsu.shape)
    feats[0, 0, rc[0], rc[1]] = 1.0
    grid_from_ego = torch.tensor(
        (world_from_grid.inverse() @ world_from_ego).as_matrix(), dtype=torch.float32
    )
    warped, valid = RsuWarp(ego, rsu)(feats, grid_from_ego[None])
    peak = np.unravel_index(int(warped[0, 0].argmax()), ego.shape)
    np.testing.assert_allclose(ego.grid_to_metric(np.array(peak)), [10.5, 2.5], atol=1.0)
    assert valid[0, 0].float().mean() < 1.0, "cells beyond the RSU grid are marked invalid"


def test_rsu_warp_is_the_geometry_warp_batched() -> None:
    ego, rsu = BevGrid(15, 5, 6, 6, 0.25), BevGrid(20, 20, 20, 20, 0.5)
    world_from_grid = Pose.planar(250.0, -40.0, 0.7)
    # the first ego grid reaches past the RSU grid's front edge, the second lies inside it
    poses = [world_from_grid @ Pose.planar(15.0, 3.0, 0.2), Pose.planar(240.0, -45.0, -0.4)]
    grid_from_ego = torch.tensor(
        np.stack([(world_from_grid.inverse() @ p).as_matrix() for p in poses]), dtype=torch.float32
    )
    warp = RsuWarp(ego, rsu)
    got = warp.coords(grid_from_ego).double().numpy()
    _, valid = warp(torch.zeros(2, 1, *rsu.shape), grid_from_ego)
    for b, world_from_ego in enumerate(poses):
        want, inside = warp_grid(rsu, world_from_grid, ego, world_from_ego)
        np.testing.assert_allclose(got[b], want, atol=1e-5)
        np.testing.assert_array_equal(valid[b, 0].numpy() > 0.5, inside)
    assert 0 < valid[0].sum() < valid[0].numel()


def test_fusion_weighs_each_cell_by_a_softmax_over_both_confidences() -> None:
    torch.manual_seed(5)
    fusion = UncertaintyFusion(8).eval()
    ego, rsu, rsu_conf = torch.randn(2, 8, 12, 10), torch.randn(2, 8, 12, 10), torch.randn(2, 1, 12, 10)
    valid = torch.ones(2, 1, 12, 10)
    valid[:, :, :, :4] = 0.0  # the RSU does not cover the left columns
    with torch.no_grad():
        got = fusion(ego, rsu, rsu_conf, valid)
        # the paper's form: a softmax over the (ego, RSU) confidence logits, -inf where uncovered
        rsu_logit = fusion.rsu_conf(torch.cat([rsu, rsu_conf], 1)).masked_fill(valid < 0.5, float("-inf"))
        w = torch.softmax(torch.cat([fusion.ego_conf(ego), rsu_logit], 1), dim=1)
        torch.testing.assert_close(got, fusion.refine(w[:, :1] * ego + w[:, 1:] * rsu))
        # no coverage anywhere: exactly the vehicle-only path
        alone = fusion(ego, None, None, None)
        torch.testing.assert_close(fusion(ego, rsu, rsu_conf, torch.zeros_like(valid)), alone, rtol=0, atol=0)
        assert not torch.allclose(got, alone)


def test_projection_matches_the_camera_model() -> None:
    cam = PinholeCamera.from_fov(
        96, 64, 70.0, camera_from_body_mount(Pose.from_xyz_ypr(0.0, 0.0, 6.0, 0.4, 0.5))
    )
    cells = np.random.default_rng(0).uniform(-20, 40, (200, 3)) * [1, 1, 0]
    uv, valid = project_points(
        torch.tensor(cells, dtype=torch.float32),
        torch.tensor(cam.intrinsics, dtype=torch.float32)[None, None],
        torch.tensor(cam.camera_from_world.as_matrix(), dtype=torch.float32)[None, None],
        (64, 96),
    )
    ref_uv, ref_valid = cam.project(cells)
    assert np.array_equal(valid[0, 0].numpy(), ref_valid)
    np.testing.assert_allclose(uv[0, 0].numpy()[ref_valid], ref_uv[ref_valid], atol=1e-3)


def test_backbone_pretrained_must_be_a_local_file(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        Backbone(pretrained=str(tmp_path / "missing.pth"))
    torch.save(torch.nn.Linear(2, 2).state_dict(), tmp_path / "wrong.pth")
    with pytest.raises(ValueError, match="does not look like torchvision ResNet"):
        Backbone(pretrained=str(tmp_path / "wrong.pth"))
    light = Backbone(stages=("layer2", "layer3"))
    assert not any(name.startswith("body.layer4") for name, _ in light.named_parameters())


@pytest.mark.parametrize(
    ("stages", "stride"), [(("layer2", "layer3"), 8), (("layer1", "layer2", "layer3"), 4)]
)
def test_backbone_stride_follows_its_finest_stage(stages: tuple[str, ...], stride: int) -> None:
    net = Backbone(channels=16, stages=stages)
    assert net.stride == stride and net(torch.randn(1, 3, 64, 96)).shape == (
        1,
        16,
        64 // stride,
        96 // stride,
    )
    with pytest.raises(ValueError, match="consecutive"):
        Backbone(stages=("layer1", "layer3"))
    model = build_network(small_cfg(backbone={"channels": 32, "stages": stages}))
    out = model(**{k: v for k, v in inputs().items() if not k.startswith("rsu") and k != "grid_from_ego"})
    assert out[-1]["pred_points"].shape == (2, 6, 5, 2)


def test_bev_encoder_keeps_the_grid_and_widens_the_context() -> None:
    torch.manual_seed(0)
    encoder = BevEncoder(8, blocks=2).eval()
    x = torch.randn(1, 8, 61, 31, requires_grad=True)  # odd sizes: the U-Net must come back exactly
    y = encoder(x)
    assert y.shape == x.shape
    y[0, :, 30, 15].sum().backward()
    seen_rows = (x.grad[0].abs().sum(dim=(0, 2)) > 0).nonzero()
    assert int(seen_rows.max() - seen_rows.min()) >= 40  # a single 3x3 conv would see 3 rows
    with pytest.raises(ValueError, match="bev_encoder.blocks"):
        BevEncoder(8, blocks=0)
    # configs written before the encoder existed (blocks 0) build the network they were trained with
    assert isinstance(build_network(small_cfg(bev_encoder={"blocks": 0})).bev_encoder, torch.nn.Identity)


def live_model(**extra: object) -> tuple:
    """(model in eval mode with point heads that depend on the BEV, x, vehicle args, RSU args)."""
    torch.manual_seed(0)
    model = build_network(small_cfg(**extra)).eval()
    for head in model.decoder.reg_heads:  # zero at init: the points would not depend on the BEV yet
        torch.nn.init.normal_(head[-1].weight, std=0.1)
    x = inputs()
    args = (x["front"], x["front_intrinsics"], x["cam_from_ego"])
    rsu = (x["rsu_images"], x["rsu_intrinsics"], x["rsu_cam_from_grid"], x["rsu_mask"])
    return model, x, args, rsu


def test_bf16_convolutions_keep_the_points_in_fp32() -> None:
    model, x, args, rsu = live_model(view_transform={"kind": "ipm"})
    with torch.no_grad():
        exact = model(*args, model.encode_rsu(*rsu), x["grid_from_ego"])[-1]
        model.set_precision("bf16")
        message = model.encode_rsu(*rsu)
        fast = model(*args, message, x["grid_from_ego"])[-1]
    assert message.dtype == torch.float32 and fast["pred_points"].dtype == torch.float32
    assert fast["bev_seg"].dtype == torch.float32
    # bf16 keeps ~3 significant digits: close to the fp32 network, not equal to it
    diff = (fast["pred_points"] - exact["pred_points"]).abs().max().item()
    assert 0 < diff < 0.02
    torch.testing.assert_close(fast["pred_logits"], exact["pred_logits"], atol=0.1, rtol=0.05)
    with pytest.raises(ValueError, match="precision: 'fp16', expected one of"):
        model.set_precision("fp16")


@pytest.mark.parametrize("kind", ["gkt", "ipm", "lss"])
def test_channels_last_weights_compute_what_contiguous_ones_do(kind: str) -> None:
    model, x, args, rsu = live_model(view_transform={"kind": kind}, ground_detail={"width": 8})
    assert model.backbone.mix[0].weight.is_contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        fast = model(*args, model.encode_rsu(*rsu), x["grid_from_ego"])[-1]
        model.to(memory_format=torch.contiguous_format)
        assert model.backbone.mix[0].weight.is_contiguous()
        plain = model(*args, model.encode_rsu(*rsu), x["grid_from_ego"])[-1]
    for key in ("pred_logits", "pred_points", "bev_seg"):
        torch.testing.assert_close(fast[key], plain[key], atol=1e-4, rtol=1e-4)


def test_paper_presets_are_the_papers_network_at_maptrs_widths() -> None:
    for preset, resnet in (("paper-r18", "resnet18"), ("paper-r50", "resnet50")):
        run = load_run_config(preset)
        cfg = run.network
        assert (cfg.backbone.name, cfg.backbone.channels, cfg.image_size) == (resnet, 256, (1080, 1920))
        d = cfg.decoder
        assert (d.instances, d.points, d.layers, d.heads, d.ffn, d.self_attn) == (
            50,
            20,
            6,
            8,
            512,
            "decoupled",
        )
        t = run.train
        assert (t.lr, t.backbone_lr_mult, t.weight_decay, t.milestones, t.gamma) == (
            2e-4,
            0.1,
            1e-4,
            (0.7, 0.9),
            1 / 3,
        )


def test_only_the_resnet_learns_at_the_backbone_rate() -> None:
    model = build_network(small_cfg())
    optimizer, _ = build_optimizer(model, TrainConfig(), total_steps=10)
    slow = {id(p) for p in optimizer.param_groups[1]["params"]}
    assert slow == {id(p) for p in model.backbone.body.parameters()}
    assert not slow & {id(p) for p in [*model.backbone.fpn.parameters(), *model.backbone.mix.parameters()]}


def test_an_absent_rsu_does_not_enter_the_decompressors_batch_statistics() -> None:
    model = build_network(small_cfg()).train()
    features = torch.randn(4, model.cfg.bottleneck_channels, 20, 20)
    features[1:] = 0.0  # three items whose link dropped
    alone = model.decompress(features[:1], torch.tensor([True]))
    mixed = model.decompress(features, torch.tensor([True, False, False, False]))
    torch.testing.assert_close(mixed[:1], alone)
    assert mixed[1:].abs().max() == 0
