"""`v2i rescore`: fit a trained network's pair scores (shared/model/rescorer.py).

The network runs over the train split of datasets it was not trained on: a V&I network with the
RSU and with the link down (``modes_for``), a vehicle-only one without the RSU. Each (instance, class)
pair is labelled a true or false positive at each threshold the way the evaluation's greedy
matching labels it when the pairs are ranked by the line-evidence score; the MLP learns those
labels, and the checkpoint is written again with it. Only the rescorer learns; the network's
weights are copied unchanged.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from shared.data.loader import V2IDataset
from shared.map_elements import CLASSES, MapElement
from shared.metrics.chamfer_ap import chamfer_scores, match_frame, resample_elements
from shared.model.config import Precision
from shared.model.inputs import collate
from shared.model.rescorer import THRESHOLDS, Rescorer, pair_parts
from shared.model.v2i_hd import V2IHD
from shared.training.checkpoint import model_from, read, save_with_fitted
from shared.training.data import MapDataset
from shared.training.device import pick_device
from shared.training.train import forward_batch, to_device


def greedy_labels(
    points: np.ndarray, base: np.ndarray, gt: list[MapElement], thresholds: tuple[float, ...] = THRESHOLDS
) -> np.ndarray:
    """One frame: points (N, Nv, 2) metres, base (N, K) scores, its GT -> (N, K, T) bool: whether
    each pair, drawn as its class, is a true positive at each threshold when the frame's pairs of
    that class are matched greedily in ``base`` order (shared.metrics.chamfer_ap)."""
    labels = np.zeros((*base.shape, len(thresholds)), dtype=bool)
    for k, cls in enumerate(CLASSES):
        truth = [e for e in gt if e.cls == cls]
        if not truth:
            continue
        pair = chamfer_scores(
            resample_elements([MapElement(cls, p) for p in points]), resample_elements(truth)
        )  # (N, G)
        for t, threshold in enumerate(thresholds):
            labels[:, k, t] = match_frame(pair, base[:, k], threshold)
    return labels


def modes_for(model: V2IHD) -> list[str]:
    """The inputs a network meets in service: a V&I network also runs with the link down (the
    vehicle decodes alone when no RSU frame arrives in time), so its rescorer learns both; a
    vehicle-only network never had an RSU and is fitted without one."""
    return ["v"] if model.cfg.train.mode == "v" else ["vi", "v"]


def service_batches(
    model: V2IHD, datasets: list[V2IDataset], stride: int, device: torch.device, task: str, progress: bool
) -> Iterator[tuple[dict, dict[str, list[MapElement]]]]:
    """Every ``stride``-th train sample of each dataset, in each of ``modes_for(model)``, as
    batches of 4 on ``device``, each with its dataset's GT by token; ``task`` names the bar."""
    for ds in datasets:
        indices = list(range(0, len(ds), stride))
        gts = {s.token: s.gt for s in (ds[i] for i in indices)}
        for mode in modes_for(model):
            view = Subset(MapDataset(ds, model.cfg, mode, augment=False), indices)
            loader = DataLoader(view, batch_size=4, collate_fn=collate)
            for batch in tqdm(loader, disable=not progress, desc=f"{task} {ds.root.name} {mode}"):
                yield to_device(batch, device), gts


@dataclass
class PairRows:
    """The fit's rows, (R, S + P) features as ``pair_features`` lays them out, held compactly:
    what all K classes of an instance share once per instance (the network features are most of
    it: 3 C numbers), the class's own cues once per pair. Row r is instance r // K's part, then
    pair r's. For a paper-size network (C = 256) that is about a third of the dense memory."""

    instance: Tensor  # (R / K, S)
    per_class: Tensor  # (R, P)
    classes: int  # K

    @classmethod
    def dense(cls, features: Tensor) -> PairRows:
        """(R, F) features laid out already -> rows with no shared part."""
        return cls(features.new_zeros(len(features), 0), features, 1)

    def __len__(self) -> int:
        return len(self.per_class)

    @property
    def width(self) -> int:
        return self.instance.shape[1] + self.per_class.shape[1]

    def __getitem__(self, rows: Tensor) -> Tensor:
        """(M,) row indices -> (M, S + P) features."""
        return torch.cat([self.instance[rows // self.classes], self.per_class[rows]], 1)

    def moments(self, chunk: int = 65536) -> tuple[Tensor, Tensor]:
        """-> (mean, std) (S + P,) over all R rows, each instance counted once per class; summed
        in float64 ``chunk`` rows at a time, so no copy of the rows is made."""
        k = self.classes
        parts = [(self.instance, k), (self.per_class, 1)]
        means = [chunked_sum(x, chunk) / len(x) for x, _ in parts]
        squares = [
            weight * chunked_sum(x, chunk, centre=m) for (x, weight), m in zip(parts, means, strict=True)
        ]
        var = torch.cat(squares) / max(len(self) - 1, 1)
        return torch.cat(means).float(), var.sqrt().float()


def chunked_sum(x: Tensor, chunk: int, centre: Tensor | None = None) -> Tensor:
    """(R, F) -> (F,) float64: the column sums of x, or of (x - centre) ** 2, ``chunk`` rows at a time."""
    total = torch.zeros(x.shape[1], dtype=torch.float64)
    for start in range(0, len(x), chunk):
        part = x[start : start + chunk].double()
        total += (part if centre is None else (part - centre).square()).sum(0)
    return total


def collect(
    model: V2IHD,
    datasets: list[V2IDataset],
    stride: int,
    device: torch.device,
    network_features: bool = True,
    progress: bool = True,
) -> tuple[PairRows, Tensor]:
    """-> (rows of R pairs, labels (R, T) float) of every pair of every ``stride``-th train sample
    of each train split, in each of ``modes_for(model)`` (``pair_parts`` with network_features)."""
    grid = model.ego_grid
    power = model.cfg.decoder.seg_rescore
    instance, per_class, labels = [], [], []
    for batch, gts in service_batches(model, datasets, stride, device, "rescore", progress):
        with torch.no_grad():
            outputs = forward_batch(model, batch)
            present = batch["rsu_present"]
            shared, own, base = pair_parts(outputs, grid, present, power, network_features)
        points = grid.denormalize(outputs[-1]["pred_points"].float().cpu().numpy())
        for i, token in enumerate(batch["tokens"]):
            labels.append(torch.from_numpy(greedy_labels(points[i], base[i].cpu().numpy(), gts[token])))
        instance.append(shared.cpu().flatten(0, 1))
        per_class.append(own.cpu().flatten(0, 2))
    rows = PairRows(torch.cat(instance), torch.cat(per_class), own.shape[2])
    return rows, torch.stack(labels).flatten(0, 2).float()


def fit(
    rows: PairRows,
    labels: Tensor,
    hidden: int,
    steps: int,
    lr: float = 3e-3,
    batch: int = 8192,
    seed: int = 0,
    chunk: int = 65536,
) -> tuple[Rescorer, float]:
    """Fit a Rescorer to R rows of features and (R, T) labels with BCE -> (rescorer, final loss
    over all rows, computed ``chunk`` rows at a time)."""
    torch.manual_seed(seed)
    rescorer = Rescorer(hidden, rows.width)
    mean, std = rows.moments()
    rescorer.mean.copy_(mean)
    # a feature constant in the fit (the RSU flag of a vehicle-only network) keeps its scale, so
    # that another value in service moves it by its difference, not by a thousand deviations
    rescorer.std.copy_(torch.where(std < 1e-3, torch.ones_like(std), std))
    opt = torch.optim.AdamW(rescorer.parameters(), lr, weight_decay=1e-4)
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    for _ in range(steps):
        picked = torch.randint(0, len(rows), (min(batch, len(rows)),))
        loss = bce(rescorer(rows[picked]), labels[picked])
        opt.zero_grad()
        loss.backward()
        opt.step()
    rescorer.eval()
    total = 0.0
    with torch.no_grad():
        for start in range(0, len(rows), chunk):
            part = torch.arange(start, min(start + chunk, len(rows)))
            total += float(bce(rescorer(rows[part]), labels[part], reduction="sum"))
    return rescorer, total / labels.numel()


def require_fit_sizes(**options: int) -> None:
    """ValueError naming the command-line options (``every=2`` is ``--every``) unless each is >= 1."""
    if any(v < 1 for v in options.values()):
        names = [f"--{k.replace('_', '-')}" for k in options]
        listed = ", ".join(names[:-1]) + " and " + names[-1] if len(names) > 1 else names[0]
        raise ValueError(f"{listed} must be >= 1, got {', '.join(str(v) for v in options.values())}")


def fitting_inputs(
    checkpoint: Path, data_dirs: list[Path], out: Path, what: str, device: str | None
) -> tuple[dict, V2IHD, list[V2IDataset]]:
    """What ``v2i rescore`` and ``v2i refine`` fit on -> (the checkpoint's payload, its network on
    the device, the datasets' train splits). Every folder is checked before the first pass, and a
    training checkpoint is not overwritten: the shipped form drops its resumable state."""
    payload = read(checkpoint)
    datasets = [V2IDataset(d, split="train") for d in data_dirs]
    if "optimizer" in payload and Path(out).resolve() == Path(checkpoint).resolve():
        raise ValueError(
            f"{checkpoint} is a training checkpoint (resumable state): write the {what} file elsewhere"
        )
    model, _ = model_from(checkpoint, payload, pick_device(device))
    return payload, model, datasets


def rescore_checkpoint(
    checkpoint: Path,
    data_dirs: list[Path],
    out: Path,
    command: str,
    hidden: int = 64,
    steps: int = 3000,
    stride: int = 2,
    precision: Precision = "bf16",
    network_features: bool = True,
    device: str | None = None,
    progress: bool = True,
) -> dict:
    """Fit ``checkpoint``'s rescorer on ``data_dirs`` and write checkpoint + rescorer to ``out``
    in the shipped form (atomically; ``out`` may be ``checkpoint`` unless that is a training
    checkpoint, whose resumable state the shipped form would drop). The network's forward passes
    run in ``precision`` (bf16 by default, as training runs; the shipped files were fitted so and
    score within 0.1 mAP of the offline fits when evaluated in fp32, ``v2i evaluate``'s default);
    the metadata records it. network_features: the rescorer also reads the network's instance
    features and its fused BEV along each element (``pair_features``). Returns what the metadata
    records of the fit."""
    require_fit_sizes(hidden=hidden, steps=steps, every=stride)
    payload, model, datasets = fitting_inputs(checkpoint, data_dirs, out, "rescored", device)
    if model.cfg.loss.seg == 0:
        raise ValueError(
            f"{checkpoint}: the rescorer reads the BEV line head, which this network never trained"
        )
    model.set_precision(precision)
    on = next(model.parameters()).device
    rows, labels = collect(model, datasets, stride, on, network_features, progress)
    rescorer, loss = fit(rows, labels, hidden, steps)
    fitted = {
        "data": [str(d) for d in data_dirs],
        "modes": modes_for(model),
        "pairs": len(rows),
        "positive_rate": [round(float(p), 4) for p in labels.mean(0)],
        "steps": steps,
        "precision": precision,
        "network_features": network_features,
        "bce": round(loss, 5),
        "command": command,
    }
    settings = {"hidden": hidden, "network_features": network_features}
    save_with_fitted(payload, out, "rescorer", rescorer, settings, fitted)
    return fitted
