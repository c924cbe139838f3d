"""ONNX export of the shipped checkpoints: onnxruntime computes what PyTorch computes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from shared.checkpoint import CheckpointError, load_pipeline
from shared.cli import main
from shared.data.loader import V2IDataset
from shared.export.onnx_graphs import export_checkpoint
from shared.export.onnx_runtime import onnx_pipeline
from shared.launch import RsuSpec, Scenario, VehicleSpec, launch
from shared.model.inputs import collate, encode
from shared.pipeline.pipeline import FrameInputs
from tests.test_system import free_port

ROOT = Path(__file__).parents[1]
CHECKPOINTS = {"vi": ROOT / "checkpoints" / "tiny-vi.pt", "v": ROOT / "checkpoints" / "tiny-v.pt"}
POINTS_M, SCORES = 1e-3, 1e-4  # the tolerances; measured here: 6e-4 m and 5e-7 at the network


class Exports:
    """Each shipped file's export folder, made the first time a test asks for it (about 40 s)."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def __getitem__(self, name: str) -> Path:
        folder = self.root / name
        if not (folder / "manifest.json").is_file():
            export_checkpoint(CHECKPOINTS[name], folder)
        return folder


@pytest.fixture(scope="module")
def exports(tmp_path_factory: pytest.TempPathFactory) -> Exports:
    return Exports(tmp_path_factory.mktemp("onnx"))


def frame_inputs(ds: V2IDataset, i: int, cfg) -> tuple[tuple, tuple, torch.Tensor]:
    """A real sample's RSU cameras, front camera and grid_from_ego, as a batch of one."""
    s = ds[i]
    images = [ds.load_image(r.view) for r in s.roadside]
    batch = collate([encode(s, ds.load_image(s.front), images, cfg)])
    rsu = tuple(batch[k] for k in ("rsu_images", "rsu_intrinsics", "rsu_cam_from_grid", "rsu_mask"))
    front = tuple(batch[k] for k in ("front", "front_intrinsics", "cam_from_ego"))
    return rsu, front, batch["grid_from_ego"]


def run(pipeline, rsu: tuple, front: tuple, grid_from_ego: torch.Tensor, fused: bool) -> tuple:
    """(message, the network's last layer, the default profile's scored map) of one frame."""
    with torch.no_grad():
        message = pipeline.network.encode_rsu(*rsu) if fused else None
        ego = pipeline.network.encode_ego(*front)
        pose = grid_from_ego if fused else None
        last = pipeline.network.decode_map(ego, message, pose)[-1]
        items = pipeline.frame(ego, FrameInputs(torch.tensor([fused]), *front, [None]), message, pose)
    return message, last, items


# the vehicle-only file's export in make test-all only: the same graphs, 30 s more
@pytest.mark.parametrize("name", ["vi", pytest.param("v", marks=pytest.mark.slow)])
def test_onnxruntime_maps_what_pytorch_maps(exports: Exports, small_dataset: Path, name: str) -> None:
    checkpoint = CHECKPOINTS[name]
    torch_pipeline, _ = load_pipeline(checkpoint)
    ort_pipeline = onnx_pipeline(load_pipeline(checkpoint)[0], exports[name], checkpoint, threads=2)
    grid = torch_pipeline.grid
    extent = torch.tensor([grid.front + grid.rear, grid.left + grid.right])  # the points' [0, 1] -> metres
    ds = V2IDataset(small_dataset)
    for i in range(len(ds)):
        inputs = frame_inputs(ds, i, torch_pipeline.network.cfg)
        fused = name == "vi"
        m0, last0, items0 = run(torch_pipeline, *inputs, fused)
        m1, last1, items1 = run(ort_pipeline, *inputs, fused)
        if fused:
            torch.testing.assert_close(m1, m0, atol=1e-4, rtol=1e-4)
        moved = (last1["pred_points"] - last0["pred_points"]).abs() * extent
        assert float(moved.max()) < POINTS_M
        scores = (last1["pred_logits"].sigmoid() - last0["pred_logits"].sigmoid()).abs()
        assert float(scores.max()) < SCORES
        # and after the default profile's stages (the heads on onnxruntime, the rest in PyTorch)
        assert [e.cls for e, _ in items1] == [e.cls for e, _ in items0]
        for (e0, s0), (e1, s1) in zip(items0, items1, strict=True):
            assert abs(s1 - s0) < SCORES and float(np.abs(e1.points - e0.points).max()) < POINTS_M


def test_the_manifest_names_every_graph_and_what_runs_outside(exports: Exports) -> None:
    manifest = json.loads((exports["vi"] / "manifest.json").read_text())
    assert set(manifest["graphs"]) == {
        "rsu", "vehicle_ego", "vehicle_map", "vehicle_map_alone",
        "rescorer", "strip_refiner", "crossing_refiner", "placement_scorer",
    }  # fmt: skip
    assert manifest["opset"] == 18 and "codec" in manifest["outside_onnx"]
    rsu = manifest["graphs"]["rsu"]
    assert rsu["runs_on"] == "rsu" and [i["name"] for i in rsu["inputs"]][-1] == "cam_mask"
    assert rsu["outputs"][0]["name"] == "message" and rsu["outputs"][0]["shape"][:2] == [1, 17]
    assert manifest["graphs"]["strip_refiner"]["inputs"][0]["shape"][0] == "elements"  # any count


@pytest.mark.slow
def test_a_vehicle_only_network_has_no_rsu_half_to_export(exports: Exports) -> None:
    graphs = json.loads((exports["v"] / "manifest.json").read_text())["graphs"]
    assert "rsu" not in graphs and "vehicle_map" not in graphs and "vehicle_map_alone" in graphs


def test_an_export_of_another_checkpoint_is_refused(exports: Exports) -> None:
    with pytest.raises(CheckpointError, match="exported from .*tiny-vi.pt, not from .*tiny-v.pt"):
        onnx_pipeline(load_pipeline(CHECKPOINTS["v"])[0], exports["vi"], CHECKPOINTS["v"], threads=1)


def test_v2i_export_refuses_a_missing_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["export", str(tmp_path / "nope.pt"), "--out", str(tmp_path)]) == 2
    assert "nope.pt: checkpoint file is missing" in capsys.readouterr().err


def test_rsu_and_vehicle_run_on_onnxruntime_over_zenoh(
    exports: Exports, small_dataset: Path, tmp_path: Path
) -> None:
    sequence = V2IDataset(small_dataset, split="val")[0].sequence
    onnx = exports["vi"]
    scenario = Scenario(
        name="onnx",
        data=small_dataset,
        checkpoint=CHECKPOINTS["vi"],
        port=free_port(),
        start_delay_s=12,  # both processes up, sessions built and the RSU heard, on 2 cores
        speed=0.25,  # a quarter of the recorded rate: two ONNX models on 2 cores keep up
        timeout_s=120,
        rsus=[RsuSpec(sequence=sequence, onnx=onnx)],
        vehicles=[VehicleSpec(sequence=sequence, sync="sync", deadline_ms=2000, onnx=onnx)],
    )
    summary = launch(scenario, tmp_path)
    assert summary["exit_codes"] == [0, 0], (tmp_path / "rsu0.log").read_text()[-2000:]
    vehicle, rsu = summary["vehicles"][0], summary["rsus"][0]
    assert vehicle["runtime"] == "onnx" and vehicle["frames"] == 3
    assert rsu["published"] == 3 and vehicle["rsu_messages"]["used"] >= 1  # ONNX message, ONNX fusion
    assert vehicle["signed"] and vehicle["rsu_messages"]["rejected"] == {}
    assert vehicle["accuracy"]["mAP"] >= 0  # scored against the drive's GT like any run


def test_runtime_onnx_without_its_export_folder_is_refused_at_the_command_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["vehicle", "--data", str(tmp_path), "--checkpoint", str(CHECKPOINTS["vi"]), "--runtime", "onnx"]
    assert main(args) == 2
    assert "runtime onnx runs an export folder, which onnx (--onnx DIR) names" in capsys.readouterr().err
