"""Running an export folder (``v2i export``) on onnxruntime: ``--runtime onnx`` of ``v2i rsu`` and
``v2i vehicle``.

``OnnxNetwork`` answers the calls the services and ``MapPipeline`` make of a ``V2IHD``
(``encode_rsu``, ``encode_ego``, ``decode_map``, ``cfg``) from the graphs; ``run_heads_on_onnx``
points the profile's fitted heads' forward at theirs. The stages the manifest lists as outside
ONNX keep running in PyTorch around them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from shared.checkpoint import CheckpointError
from shared.export.onnx_graphs import MAP_OUTPUTS, file_digest, read_manifest
from shared.model.config import NetworkConfig
from shared.pipeline.pipeline import MapPipeline


def session(path: Path, threads: int):
    """An onnxruntime CPU session of one graph, on ``threads`` threads."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3  # its warnings about unused initializers are not the user's
    # its threads would otherwise spin for a while after each run, taking the cores from the
    # PyTorch stages around the graphs (4 ms softmaxes after a refiner, measured on 2 cores)
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


class Graph:
    """One graph as a function of torch tensors: inputs in its declared order -> its outputs."""

    def __init__(self, path: Path, threads: int) -> None:
        self.session = session(path, threads)
        self.names = [i.name for i in self.session.get_inputs()]

    def __call__(self, *inputs: Tensor) -> list[Tensor]:
        feed = {name: x.detach().cpu().numpy() for name, x in zip(self.names, inputs, strict=True)}
        return [torch.from_numpy(np.asarray(y)) for y in self.session.run(None, feed)]


class OnnxNetwork:
    """The network halves of an export, with ``V2IHD``'s signatures (batch 1)."""

    def __init__(self, folder: Path, manifest: dict, cfg: NetworkConfig, threads: int = 1) -> None:
        self.cfg = cfg
        self.graphs = {name: Graph(folder / g["file"], threads) for name, g in manifest["graphs"].items()}

    def encode_rsu(
        self, images: Tensor, intrinsics: Tensor, cam_from_grid: Tensor, cam_mask: Tensor
    ) -> Tensor:
        real = cam_mask[0].to(torch.bool)  # the cameras the RSU has, not its padding slots
        cameras = (images[:, real], intrinsics[:, real], cam_from_grid[:, real], cam_mask[:, real])
        return self.graphs["rsu"](*cameras)[0]

    def encode_ego(self, front: Tensor, front_intrinsics: Tensor, cam_from_ego: Tensor) -> Tensor:
        return self.graphs["vehicle_ego"](front, front_intrinsics, cam_from_ego)[0]

    def decode_map(
        self, ego: Tensor, rsu_message: Tensor | None = None, grid_from_ego: Tensor | None = None
    ) -> list[dict[str, Tensor]]:
        """The last two decoder layers' outputs (what the stages after the network read): the
        next-to-last with its logits and points only."""
        if rsu_message is None:
            outputs = self.graphs["vehicle_map_alone"](ego)
        else:
            outputs = self.graphs["vehicle_map"](ego, rsu_message, grid_from_ego)
        last = dict(zip(MAP_OUTPUTS, outputs, strict=False))
        prev = dict(zip(("pred_logits", "pred_points"), outputs[len(MAP_OUTPUTS) :], strict=True))
        return [prev, last]


def run_heads_on_onnx(pipeline: MapPipeline, network: OnnxNetwork) -> None:
    """The profile's fitted heads compute their forward in their exported graphs."""
    modules = {
        "rescorer": pipeline.heads.rescorer,
        "strip_refiner": pipeline.strip_refiner,
        "crossing_refiner": pipeline.crossing_refiner,
        "placement_scorer": pipeline.heads.placement_scorer,
    }
    for name, module in modules.items():
        graph = network.graphs.get(name)
        if module is not None and graph is not None:
            module.forward = lambda *x, graph=graph: graph(*x)[0]  # the instance's forward, not the class's


def onnx_pipeline(pipeline: MapPipeline, folder: Path, checkpoint: Path, threads: int) -> MapPipeline:
    """``pipeline`` (loaded from ``checkpoint``) with its network and heads run by the export in
    ``folder``; CheckpointError when that export was made from another file."""
    manifest = read_manifest(folder)
    if manifest["checkpoint_sha256"] != file_digest(checkpoint):
        raise CheckpointError(
            f"{folder / 'manifest.json'}: exported from {manifest['checkpoint']}, not from {checkpoint} "
            f"(v2i export {checkpoint} --out {folder})"
        )
    network = OnnxNetwork(folder, manifest, pipeline.network.cfg, threads)
    run_heads_on_onnx(pipeline, network)
    pipeline.network = network  # type: ignore[assignment]  # the calls MapPipeline makes
    return pipeline
