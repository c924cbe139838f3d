"""Pictures of samples and maps: vectors projected into the cameras and drawn in BEV."""

from __future__ import annotations

import cv2
import numpy as np

from shared.data.sample import Sample
from shared.geometry import BevGrid, PinholeCamera
from shared.map_elements import MapClass, MapElement, transform_elements

# BGR; the paper's figures show dividers yellow, stop lines blue, crossings purple.
COLORS = {
    MapClass.DIVIDER: (0, 210, 255),
    MapClass.STOP_LINE: (255, 140, 0),
    MapClass.PED_CROSSING: (200, 60, 170),
}
PANEL_WIDTH = 640
PREDICTION_COLOR = (255, 255, 255)  # predictions are white lines (with class-coloured points in BEV)
# Pictures and map.geojson draw predictions above this score; metrics use every kept one. The
# fitted scores are true-positive probabilities, so 0.1 keeps about as many elements a frame as
# the GT holds (chosen for the best F1 within 1 m over 0.03-0.2 on data/tiny val).
SHOW_SCORE = 0.1


def draw_on_camera(
    image: np.ndarray,
    camera: PinholeCamera,
    elements_world: list[MapElement],
    thickness: int = 2,
    predictions_world: list[MapElement] | None = None,
) -> np.ndarray:
    """World-frame elements (z = 0) projected into a camera image, clipped at the near plane, in
    their class colours; predictions, if given, as thin white lines over them."""
    out = image.copy()
    drawn = [(e, COLORS[e.cls], thickness) for e in elements_world]
    drawn += [(e, PREDICTION_COLOR, 1) for e in predictions_world or []]
    for e, color, width in drawn:
        pts = np.column_stack([e.points[:, :2], np.zeros(len(e.points))])
        for piece in camera.project_polyline(pts, closed=e.closed):
            px = np.round(np.clip(piece, -1e5, 1e5) * 4).astype(np.int32)
            cv2.polylines(out, [px], False, color, width, cv2.LINE_AA, shift=2)
    return out


def draw_bev(
    elements: list[MapElement],
    bev: BevGrid,
    px_per_m: float = 8.0,
    predictions: list[MapElement] | None = None,
    title: str = "",
    background: np.ndarray | None = None,
) -> np.ndarray:
    """Elements in ``bev``'s frame on a top-down canvas (forward up, left left), predictions thin
    and white; the ego's box at the frame's origin unless a ``background`` (an (H, W) grey image
    over ``bev``'s cells, e.g. an RSU ground tile) is drawn instead."""
    h = int(round((bev.front + bev.rear) * px_per_m))
    w = int(round((bev.left + bev.right) * px_per_m))
    canvas = np.full((h, w, 3), 30, np.uint8)
    if background is not None:
        grey = cv2.resize(background, (w, h), interpolation=cv2.INTER_NEAREST)
        canvas = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)

    def to_px(xy: np.ndarray) -> np.ndarray:
        col = (bev.left - xy[:, 1]) * px_per_m
        row = (bev.front - xy[:, 0]) * px_per_m
        return np.round(np.column_stack([col, row]) * 4).astype(np.int32)

    for x in np.arange(np.ceil(-bev.rear / 10) * 10, bev.front + 1e-6, 10.0):
        r = int((bev.front - x) * px_per_m)
        cv2.line(canvas, (0, r), (w, r), (55, 55, 55), 1)
    if background is None:
        ego = np.array([[3.7, 0.93], [-1.0, 0.93], [-1.0, -0.93], [3.7, -0.93]])
        cv2.fillPoly(canvas, [to_px(ego)], (220, 220, 220), cv2.LINE_AA, shift=2)
    for e in elements:
        cv2.polylines(canvas, [to_px(e.points[:, :2])], e.closed, COLORS[e.cls], 2, cv2.LINE_AA, shift=2)
    for e in predictions or []:
        cv2.polylines(canvas, [to_px(e.points[:, :2])], e.closed, PREDICTION_COLOR, 1, cv2.LINE_AA, shift=2)
        color = COLORS[e.cls]
        for p in to_px(e.points[:, :2]):
            cv2.circle(canvas, (int(p[0]) // 4, int(p[1]) // 4), 2, color, -1)
    if title:
        cv2.putText(canvas, title, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def _fit_width(image: np.ndarray, width: int) -> np.ndarray:
    scale = width / image.shape[1]
    return cv2.resize(image, (width, int(round(image.shape[0] * scale))), interpolation=cv2.INTER_AREA)


def _label(image: np.ndarray, text: str) -> np.ndarray:
    (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)
    cv2.rectangle(image, (4, 4), (12 + w, 12 + h), (0, 0, 0), -1)
    cv2.putText(image, text, (8, 8 + h), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def sample_figure(
    sample: Sample,
    front_image: np.ndarray,
    roadside_images: list[np.ndarray],
    predictions: list[MapElement] | None = None,
) -> np.ndarray:
    """Front camera and roadside cameras with the GT projected, and the BEV GT map, side by side;
    predictions (ego frame), if given, drawn over both as white lines."""
    gt_world = sample.gt_world()
    pred_world = transform_elements(predictions, sample.ego_pose) if predictions is not None else None

    def on_camera(image: np.ndarray, camera: PinholeCamera) -> np.ndarray:
        return draw_on_camera(image, camera, gt_world, predictions_world=pred_world)

    front = _fit_width(on_camera(front_image, sample.front.camera), PANEL_WIDTH)
    panels = [_label(front, f"vehicle front  {sample.token}")]
    half = PANEL_WIDTH // 2
    tiles = [
        _label(_fit_width(on_camera(img, r.view.camera), half), r.view.name)
        for img, r in zip(roadside_images, sample.roadside, strict=True)
    ]
    if len(tiles) % 2:
        tiles.append(np.zeros_like(tiles[0]))
    panels += [np.hstack(tiles[i : i + 2]) for i in range(0, len(tiles), 2)]
    left = np.vstack(panels)
    title = "BEV GT (ego frame)" if predictions is None else "BEV: GT colour, pred. white"
    bev = draw_bev(sample.gt, sample.bev, predictions=predictions, title=title)
    bev = cv2.resize(bev, (int(round(bev.shape[1] * left.shape[0] / bev.shape[0])), left.shape[0]))
    return np.hstack([left, bev])


def tile_figure(
    tile: np.ndarray, grid: BevGrid, gt: list[MapElement], predictions: list[MapElement]
) -> np.ndarray:
    """An RSU ground tile (H, W) uint8 over ``grid`` with the GT (class colours) and the
    predictions (white) drawn on it, both in the grid's frame: what the refiner read."""
    px_per_m = min(2.0 / grid.resolution, 900 / (grid.front + grid.rear))
    return draw_bev(gt, grid, px_per_m, predictions, "RSU ground tile: GT colour, pred. white", tile)
