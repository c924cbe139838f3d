"""``v2i export CKPT --out DIR``: both halves of a checkpoint and its post stages as ONNX graphs.

What each graph computes (batch 1; Nr RSU camera slots, C' message channels, N instances,
Nv points, K = 3 classes):

    rsu.onnx               RSU cameras -> the message tensor the codec compresses
        images (1, Nr, 3, H, W) float, intrinsics (1, Nr, 3, 3), cam_from_grid (1, Nr, 4, 4),
        cam_mask (1, Nr) bool  ->  message (1, C' + 1, Hr, Wr); Nr any number of cameras
    vehicle_ego.onnx       the front camera -> the ego BEV (runs while the message is on its way)
        front (1, 3, H, W), front_intrinsics (1, 3, 3), cam_from_ego (1, 4, 4) -> ego (1, C, He, We)
    vehicle_map.onnx       ego BEV + the RSU message and its pose -> the vector map's raw outputs
        ego, message, grid_from_ego (1, 4, 4) -> pred_logits (1, N, K), pred_points (1, N, Nv, 2),
        bev_seg (1, K, He, We), bev (1, C, He, We), instance_features (1, N, C); the layer
        before's prev_logits (1, N, K) and prev_points (1, N, Nv, 2)
    vehicle_map_alone.onnx the same for a frame without a message
    rescorer / strip_refiner / crossing_refiner / placement_scorer.onnx: the learned cores of the
        default profile's stages (their inputs' first axis is dynamic)

The network runs with ``static_shapes`` (every camera slot through the backbone, the whole RSU
grid decompressed): what PyTorch computes, to float rounding, without shapes that depend on the
data. What does not run in ONNX is listed in the manifest (``OUTSIDE_ONNX``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import warnings
from pathlib import Path

import torch
from torch import Tensor, nn

from shared.checkpoint import load_pipeline, rsu_half_id
from shared.io import write_json_atomic
from shared.model.v2i_hd import V2IHD
from shared.pipeline.pipeline import MapPipeline

OPSET = 18
MANIFEST = "manifest.json"
MAP_OUTPUTS = ("pred_logits", "pred_points", "bev_seg", "bev", "instance_features")
# and the decoder's next-to-last layer, whose scores and points the rescorer compares with the last
PREVIOUS_OUTPUTS = ("prev_logits", "prev_points")
# the default profile's stages that stay in Python around the graphs, and why
OUTSIDE_ONNX = {
    "codec": "quantization, zstd/lz4 and signing of the message (shared/wire): byte work, not tensors",
    "pair_features": "the rescorer's inputs: BEV and line evidence sampled along each element",
    "top_elements": "the frame's best pairs as MapElements in ego metres",
    "strip and edge sampling": "the refiners' strips: ground points projected into the front image "
    "and the RSU tile, then grid-sampled",
    "placement": "moving points and fitting rectangles from the refiners' offset probabilities",
    "map memory": "the full profile's drive memory (not in the default profile)",
}


class RsuHalf(nn.Module):
    def __init__(self, network: V2IHD) -> None:
        super().__init__()
        self.network = network

    def forward(self, images: Tensor, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor) -> Tensor:
        return self.network.encode_rsu(images, intrinsics, cam_from_grid, cam_mask)


class EgoHalf(nn.Module):
    def __init__(self, network: V2IHD) -> None:
        super().__init__()
        self.network = network

    def forward(self, front: Tensor, front_intrinsics: Tensor, cam_from_ego: Tensor) -> Tensor:
        return self.network.encode_ego(front, front_intrinsics, cam_from_ego)


class MapHalf(nn.Module):
    """decode_map's last layer as a tuple of MAP_OUTPUTS, then the layer before's logits and
    points: from the ego BEV alone, or with the RSU message and grid_from_ego."""

    def __init__(self, network: V2IHD) -> None:
        super().__init__()
        self.network = network

    def forward(self, ego: Tensor, *message_and_pose: Tensor) -> tuple[Tensor, ...]:
        outputs = self.network.decode_map(ego, *message_and_pose)
        last, prev = outputs[-1], outputs[-2] if len(outputs) > 1 else outputs[-1]
        return (*(last[k] for k in MAP_OUTPUTS), prev["pred_logits"], prev["pred_points"])


def network_graphs(network: V2IHD, with_rsu: bool) -> dict[str, tuple[nn.Module, dict[str, Tensor]]]:
    """Each network graph's module and example inputs (cameras at the identity, zero images):
    the RSU half and the fused map only for a network whose RSU half was trained."""
    cfg = network.cfg
    nr, (hr, wr), (h, w) = cfg.max_rsu_cameras, cfg.rsu_input_size, cfg.image_size
    k = torch.tensor([[w / 2, 0.0, w / 2], [0.0, w / 2, h / 2], [0.0, 0.0, 1.0]])
    front = {
        "front": torch.zeros(1, 3, h, w),
        "front_intrinsics": k[None],
        "cam_from_ego": torch.eye(4)[None],
    }
    with torch.no_grad():
        ego = network.encode_ego(*front.values())
    graphs = {
        "vehicle_ego": (EgoHalf(network), front),
        "vehicle_map_alone": (MapHalf(network), {"ego": ego}),
    }
    if with_rsu:
        cameras = {
            "images": torch.zeros(1, nr, 3, hr, wr),
            "intrinsics": k.repeat(1, nr, 1, 1),
            "cam_from_grid": torch.eye(4).repeat(1, nr, 1, 1),
            "cam_mask": torch.ones(1, nr, dtype=torch.bool),
        }
        message = torch.zeros(1, cfg.bottleneck_channels + 1, *cfg.rsu_bev.to_grid().shape)
        graphs["rsu"] = (RsuHalf(network), cameras)
        graphs["vehicle_map"] = (
            MapHalf(network),
            {"ego": ego, "message": message, "grid_from_ego": torch.eye(4)[None]},
        )
    return graphs


def head_graphs(pipeline: MapPipeline) -> dict[str, tuple[nn.Module, dict[str, Tensor]]]:
    """The fitted heads' cores the profile runs, with example inputs (E = 4 elements)."""
    heads, graphs = pipeline.heads, {}
    if pipeline.cfg.scores == "rescorer":
        n = pipeline.network.cfg.decoder.instances
        features = heads.rescorer.mean.numel()
        graphs["rescorer"] = (heads.rescorer, {"features": torch.zeros(1, n, 3, features)})
    refiners = {"strip_refiner": pipeline.strip_refiner, "crossing_refiner": pipeline.crossing_refiner}
    for name, refiner in refiners.items():
        if refiner is not None:
            strips = torch.zeros(4, refiner.channels, refiner.points, refiner.along_normal.numel())
            graphs[name] = (refiner, {"strips": strips, "classes": torch.zeros(4, dtype=torch.long)})
    if pipeline.cfg.placement_scores:
        features = heads.placement_scorer.weight.shape[1]
        graphs["placement_scorer"] = (
            heads.placement_scorer,
            {"features": torch.zeros(4, features), "classes": torch.zeros(4, dtype=torch.long)},
        )
    return graphs


# what each graph's outputs are called (the heads' cores: their forward's logits)
OUTPUT_NAMES = {
    "rsu": ("message",),
    "vehicle_ego": ("ego",),
    "vehicle_map": MAP_OUTPUTS + PREVIOUS_OUTPUTS,
    "vehicle_map_alone": MAP_OUTPUTS + PREVIOUS_OUTPUTS,
}
# the axes whose size a graph takes as it comes: the heads' elements (or pairs) of a frame, and
# the RSU's cameras (the runtime passes only those it has; PyTorch skips the padding slots too)
DYNAMIC_AXES = {
    "strip_refiner": (0, "elements"),
    "crossing_refiner": (0, "elements"),
    "placement_scorer": (0, "elements"),
    "rsu": (1, "cameras"),
}


def export_graph(
    module: nn.Module, inputs: dict[str, Tensor], outputs: tuple[str, ...], path: Path, dynamic: tuple | None
) -> None:
    """One module as an ONNX graph at ``path`` (torch.onnx, the torch.export-based exporter);
    dynamic: (axis, name) of every input whose size on that axis may change."""
    shapes = None
    if dynamic is not None:
        axis, name = dynamic
        size = torch.export.Dim(name, min=1, max=4096)
        shapes = tuple({axis: size} for _ in inputs)
    optimizer_log = logging.getLogger("onnxscript")
    level = optimizer_log.level
    optimizer_log.setLevel(logging.ERROR)  # its notes on the folds it skips are not the user's
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the exporter's notes on its own passes
            program = torch.onnx.export(
                module.eval(),
                tuple(inputs.values()),
                dynamo=True,
                opset_version=OPSET,
                input_names=list(inputs),
                output_names=list(outputs),
                dynamic_shapes=shapes,
                verbose=False,
            )
    finally:
        optimizer_log.setLevel(level)
    program.save(str(path))


def file_digest(path: Path) -> str:
    return "sha256:" + hashlib.sha256(path.read_bytes()).hexdigest()


def export_checkpoint(checkpoint: Path, out: Path, profile: str = "default") -> dict:
    """Every graph of ``checkpoint`` (and its ``profile``'s heads) into ``out``, and the manifest
    (``out/manifest.json``): each graph's file, side, inputs and outputs with shapes and dtypes."""
    import onnx

    pipeline, ckpt = load_pipeline(checkpoint, profile)
    network = pipeline.network
    network.static_shapes = True
    with_rsu = ckpt.trained_mode != "v"
    graphs = {**network_graphs(network, with_rsu), **head_graphs(pipeline)}
    out.mkdir(parents=True, exist_ok=True)
    entries = {}
    for name, (module, inputs) in graphs.items():
        path = out / f"{name}.onnx"
        outputs = OUTPUT_NAMES.get(name, ("logits",))
        export_graph(module, inputs, outputs, path, DYNAMIC_AXES.get(name))
        entries[name] = {
            "file": path.name,
            "runs_on": "rsu" if name == "rsu" else "vehicle",
            **graph_signature(onnx.load(str(path))),
        }
    manifest = {
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": file_digest(Path(checkpoint)),
        "model_id": rsu_half_id(ckpt) if with_rsu else None,
        "profile": profile,
        "opset": OPSET,
        "graphs": entries,
        "outside_onnx": OUTSIDE_ONNX,
    }
    write_json_atomic(out / MANIFEST, manifest)
    return manifest


def graph_signature(model: object) -> dict[str, list[dict]]:
    """An ONNX model's inputs and outputs: name, dtype and shape (a dynamic axis by its name)."""
    import onnx

    def values(items: list) -> list[dict]:
        out = []
        for v in items:
            t = v.type.tensor_type
            dims = [d.dim_value if d.HasField("dim_value") else d.dim_param for d in t.shape.dim]
            dtype = onnx.helper.tensor_dtype_to_np_dtype(t.elem_type).name
            out.append({"name": v.name, "dtype": dtype, "shape": dims})
        return out

    return {"inputs": values(model.graph.input), "outputs": values(model.graph.output)}


def read_manifest(folder: Path) -> dict:
    """An export folder's manifest; ValueError (one line) naming what is missing."""
    path = folder / MANIFEST
    if not path.is_file():
        raise ValueError(f"{path}: no ONNX export here (v2i export CHECKPOINT --out {folder} makes one)")
    return json.loads(path.read_text())
