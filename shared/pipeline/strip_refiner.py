"""Ground-strip refinement: move each decoded element's points along their normals to where the
vehicle's own camera image puts the marking.

The decoder places elements from the fused BEV, whose cells (0.5 m in the tiny preset) are
coarser than what the 0.2 m and 0.5 m thresholds ask, while one input pixel spans 0.1-0.2 m of
ground near the vehicle. This small CNN, fitted after training on the network's own predictions
for samples it was not trained on (``v2i fit``, shared/training/fit_strip_refiner.py), looks at
the front image along each element: at each of P points spread along it, T pixels sampled on the
ground along the element's normal (``strip_points``), and predicts where on that strip the
marking lies (a softmax over the T offsets, read out as its expectation). A refiner fitted with
``rsu_tile`` also reads the same strips from the RSU's ground tile
(shared/pipeline/ground_tile.py), the pole's view of the road surface, where the link delivers
one. Points no camera sees, or whose strip has no clear peak, keep the network's placement,
unless their class is one of ``fill_unsure``: then they follow the sure points next to them.
``passes`` reads the strips again around the moved points. Neither setting is a weight. The
scores are not changed.
Shapes: elements E, points along an element P, offsets along the normal T.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from shared.map_elements import CLASSES, MapClass, MapElement, resample_many
from shared.model.projection import project_points, to_sample_grid
from shared.pipeline.ground_tile import TileView

MIN_CONFIDENCE = 0.1  # peak probability over the strip under which a point is not sure
MIN_SURE_POINTS = 2  # sure points an element needs before the others follow them (filled_shifts)
FRONT_CHANNELS = 4  # RGB and seen, from the front camera
TILE_CHANNELS = 2  # grey and seen, from the RSU's ground tile


def offsets(reach_m: float, step_m: float) -> Tensor:
    """(T,) metres along the normal: -reach .. +reach in steps (T odd, 0 in the middle)."""
    half = round(reach_m / step_m)
    return torch.arange(-half, half + 1, dtype=torch.float32) * step_m


def element_normals(points: Tensor, closed: Tensor) -> Tensor:
    """(E, P, 2) metres, closed (E,) bool -> (E, P, 2) unit normals, to the left of the direction
    of travel; central differences, wrapping around for a closed ring, one-sided at a line's ends."""
    nxt = points.roll(-1, dims=1)
    prev = points.roll(1, dims=1)
    open_ = ~closed[:, None, None]
    index = torch.arange(points.shape[1], device=points.device)[None, :, None]
    nxt = torch.where(open_ & (index == points.shape[1] - 1), points, nxt)
    prev = torch.where(open_ & (index == 0), points, prev)
    tangent = F.normalize(nxt - prev, dim=-1, eps=1e-6)
    return torch.stack([-tangent[..., 1], tangent[..., 0]], dim=-1)


def strip_points(points: Tensor, normals: Tensor, along_normal: Tensor) -> Tensor:
    """(E, P, 2), (E, P, 2), (T,) -> (E, P, T, 2): each point moved by each offset along its normal."""
    return points[:, :, None] + along_normal[None, None, :, None] * normals[:, :, None]


def sample_strips(image: Tensor, intrinsics: Tensor, cam_from_ego: Tensor, strips: Tensor) -> Tensor:
    """One camera: image (3, H, W) as the network sees it, intrinsics (3, 3) for that size,
    cam_from_ego (4, 4), strips (E, P, T, 2) ego-frame ground points (z = 0) -> (E, 4, P, T):
    the image there (zero where unseen) and whether the camera sees the point."""
    e, p, t, _ = strips.shape
    flat = strips.reshape(-1, 2)
    ground = torch.cat([flat, flat.new_zeros(len(flat), 1)], dim=1)  # (E P T, 3)
    hw = tuple(image.shape[-2:])
    uv, valid = project_points(ground, intrinsics[None, None], cam_from_ego[None, None], hw)
    grid = to_sample_grid(uv[0], hw)  # (1, E P T, 2)
    pixels = F.grid_sample(image[None].float(), grid[:, None], align_corners=False)[0, :, 0]  # (3, E P T)
    seen = valid[0].float()  # (1, E P T)
    out = torch.cat([pixels * seen, seen], dim=0).view(4, e, p, t)
    return out.permute(1, 0, 2, 3).contiguous()


def placement_cues(prob: Tensor, along_normal: Tensor, seen: Tensor) -> Tensor:
    """(E, P, T) probabilities over the offsets (T,) metres, seen (E, P) bool -> (E, 2) how sure
    each element's placement is: the share of its points a camera sees, and the mean spread (m,
    the standard deviation) of where the strips put the marking at those points (0 if none is
    seen). A fitted placement scorer reads them (shared/pipeline/placement_scorer.py)."""
    expected = (prob * along_normal).sum(-1, keepdim=True)
    spread = (prob * (along_normal - expected) ** 2).sum(-1).sqrt()  # (E, P)
    seen_f = seen.float()
    mean_spread = (spread * seen_f).sum(1) / seen_f.sum(1).clamp(min=1)
    return torch.stack([seen_f.mean(1), mean_spread], dim=1)


def filled_shifts(shift: Tensor, sure: Tensor) -> Tensor:
    """(E, P) shifts along the normals (m), sure (E, P) bool -> (E, P): each point the refiner was
    not sure of takes the shift of the sure points next to it along the element, interpolated
    linearly between the nearest one before and after it (the nearest one's past the first or
    the last). An element with fewer than MIN_SURE_POINTS sure points keeps its shifts."""
    e, p = shift.shape
    index = torch.arange(p, device=shift.device).expand(e, p)
    before = torch.where(sure, index, torch.full_like(index, -1)).cummax(1).values  # nearest sure <= i
    after = torch.where(sure, index, torch.full_like(index, p)).flip(1).cummin(1).values.flip(1)  # >= i
    low, high = before.clamp(min=0), after.clamp(max=p - 1)
    at_low, at_high = shift.gather(1, low), shift.gather(1, high)
    between = at_low + (at_high - at_low) * (index - low) / (high - low).clamp(min=1)
    out = torch.where(before < 0, at_high, torch.where(after >= p, at_low, between))
    enough = sure.sum(1, keepdim=True) >= MIN_SURE_POINTS
    return torch.where(sure | ~enough, shift, out)


def for_inference(refiner: nn.Module) -> nn.Module:
    """A copy of a fitted refiner for inference only: each batch norm folded into the convolution
    before it (``fuse_conv_bn_eval``: the same numbers to float rounding), its ReLUs in place
    and the weights channels-last, which oneDNN runs 1.3-1.7 times faster on these small strips.
    Its weights no longer load into a fitted one's state dict: it is never saved."""
    fast = copy.deepcopy(refiner).eval()
    layers, fused = list(fast.body), []
    while layers:
        layer = layers.pop(0)
        if isinstance(layer, nn.Conv2d) and layers and isinstance(layers[0], nn.BatchNorm2d):
            layer = fuse_conv_bn_eval(layer, layers.pop(0))
        if isinstance(layer, nn.ReLU):
            layer = nn.ReLU(inplace=True)
        fused.append(layer)
    fast.body = nn.Sequential(*fused)
    fast.channels_last = True
    return fast.to(memory_format=torch.channels_last)


def dilated_body(channels: int, width: int, dilations: tuple[int, ...], max_across: int) -> nn.Sequential:
    """(N, channels, P, T) -> (N, width, P, T): 3x3 convolution, batch norm and ReLU per entry of
    ``dilations``, dilated that much along the element (P) and at most ``max_across`` across it
    (T), so that each point also sees where its neighbours' marking lies."""
    layers: list[nn.Module] = []
    for d in dilations:
        dt = min(d, max_across)
        layers += [
            nn.Conv2d(channels, width, 3, padding=(d, dt), dilation=(d, dt)),
            nn.BatchNorm2d(width),
            nn.ReLU(),
        ]
        channels = width
    return nn.Sequential(*layers)


def strip_input(refiner: nn.Module, x: Tensor) -> Tensor:
    """A refiner CNN's input in the memory format its weights have (``for_inference``)."""
    return x.contiguous(memory_format=torch.channels_last) if refiner.channels_last else x


class StripRefiner(nn.Module):
    """(E, S, P, T) strips, classes (E,) -> (E, P, T) logits over the offsets along the normal;
    S = 4 front channels, then 2 of the RSU tile's if ``rsu_tile``.

    Convolutions over the (P, T) strip image, dilated along the element so that each point also
    sees where its neighbours' marking lies (a line's offset changes smoothly along it)."""

    def __init__(
        self, width: int, points: int, reach_m: float, step_m: float, rsu_tile: bool = False
    ) -> None:
        super().__init__()
        self.points = points
        self.rsu_tile = rsu_tile
        self.channels_last = False  # for_inference
        self.register_buffer("along_normal", offsets(reach_m, step_m), persistent=False)
        self.channels = FRONT_CHANNELS + (TILE_CHANNELS if rsu_tile else 0)
        self.body = dilated_body(self.channels + len(CLASSES), width, (1, 1, 2, 4, 8, 1), max_across=4)
        self.head = nn.Conv2d(width, 1, 1)

    def forward(self, strips: Tensor, classes: Tensor) -> Tensor:
        e, _, p, t = strips.shape
        onehot = F.one_hot(classes, len(CLASSES)).to(strips.dtype)[:, :, None, None].expand(e, -1, p, t)
        return self.head(self.body(strip_input(self, torch.cat([strips, onehot], dim=1))))[:, 0]

    def shifts(
        self,
        logits: Tensor,
        seen: Tensor,
        classes: Tensor | None = None,
        fill_unsure: tuple[MapClass, ...] = (),
    ) -> Tensor:
        """(E, P, T) logits, seen (E, P) bool, classes (E,) -> (E, P) metres along the normal:
        the expected offset where the camera sees the point and the strip has a clear peak (the
        point is sure); else 0, or for an element of a ``fill_unsure`` class what its sure
        neighbours say (``filled_shifts``: a line's offset changes smoothly along it, and the
        decoder's error with it)."""
        prob = logits.softmax(-1)
        expected = (prob * self.along_normal).sum(-1)
        sure = seen & (prob.max(-1).values > MIN_CONFIDENCE)
        shift = torch.where(sure, expected, torch.zeros_like(expected))
        if not fill_unsure or classes is None:
            return shift
        follows = torch.tensor([CLASSES[k] in fill_unsure for k in classes.tolist()])
        follows = follows.to(shift.device)
        return torch.where(follows[:, None], filled_shifts(shift, sure), shift)

    def resampled(self, elements: list[MapElement]) -> tuple[Tensor, Tensor, Tensor]:
        """Elements -> points (E, P, 2) metres evenly along each, closed (E,), classes (E,)."""
        rings = [e.closed for e in elements]
        pts = torch.from_numpy(resample_many([e.points for e in elements], self.points, rings)).float()
        classes = torch.tensor([e.cls.index for e in elements])
        return pts, torch.tensor(rings), classes

    def strips_of(
        self,
        elements: list[MapElement],
        image: Tensor,
        intrinsics: Tensor,
        cam_from_ego: Tensor,
        tile: TileView | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Elements, one camera and the RSU tile if any -> points (E, P, 2), normals (E, P, 2),
        classes (E,) and the strips (E, S, P, T) the CNN reads (the tile's channels zero, unseen,
        without a tile)."""
        pts, closed, classes = (t.to(image.device) for t in self.resampled(elements))
        normals = element_normals(pts, closed)
        ground = strip_points(pts, normals, self.along_normal)
        strips = sample_strips(image, intrinsics, cam_from_ego, ground)
        if self.rsu_tile:
            e, _, p, t = strips.shape
            rsu = strips.new_zeros(e, TILE_CHANNELS, p, t)
            if tile is not None:
                rsu = tile.strips(ground).to(strips)
            strips = torch.cat([strips, rsu], dim=1)
        return pts, normals, classes, strips

    @torch.no_grad()
    def place(
        self,
        elements: list[MapElement],
        image: Tensor,
        intrinsics: Tensor,
        cam_from_ego: Tensor,
        tile: TileView | None = None,
        passes: int = 1,
        fill_unsure: tuple[MapClass, ...] = (),
    ) -> tuple[list[MapElement], Tensor]:
        """One frame's elements (ego metres), its front camera (``front_inputs``' tensors) and the
        RSU's ground tile if the link brought one -> the same elements, each as P points moved
        along their normals where the images say, and how sure each placement is: (E, 2)
        ``placement_cues`` of the last pass.

        Each of ``passes`` after the first reads new strips around where the last one put the
        points: a point that started near the edge of its strip is then read centred on it, and
        the normals follow the moved line. The points of a ``fill_unsure`` class that are not
        sure follow their sure neighbours (``shifts``)."""
        if not elements:
            return [], torch.zeros(0, 2)
        for _ in range(passes):
            elements, cues = self.place_once(elements, (image, intrinsics, cam_from_ego), tile, fill_unsure)
        return elements, cues

    def place_once(
        self,
        elements: list[MapElement],
        camera: tuple[Tensor, Tensor, Tensor],
        tile: TileView | None,
        fill_unsure: tuple[MapClass, ...] = (),
    ) -> tuple[list[MapElement], Tensor]:
        """One pass of ``place`` over a non-empty frame; camera: (image, intrinsics, cam_from_ego)."""
        pts, normals, classes, strips = self.strips_of(elements, *camera, tile)
        seen_flags = [FRONT_CHANNELS - 1] + ([self.channels - 1] if self.rsu_tile else [])
        seen = strips[:, seen_flags, :, strips.shape[-1] // 2].amax(1) > 0.5  # (E, P): the point in view
        logits = self.forward(strips, classes).float()
        moved = pts + self.shifts(logits, seen, classes, fill_unsure)[..., None] * normals
        cues = placement_cues(logits.softmax(-1), self.along_normal, seen).cpu()
        placed = [MapElement(e.cls, m.double().cpu().numpy()) for e, m in zip(elements, moved, strict=True)]
        return placed, cues
