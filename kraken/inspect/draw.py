"""A scene as a picture for people: map channels, agent boxes, trajectories, predictions, legend.

Geometry is the raster's, read from the sample's meta (size, resolution, raster_angle): a
scene-frame point goes to pixels by kraken.raster.config.xy_to_uv, the one definition of it;
the image is the raster enlarged `scale` times, with a legend panel on its right.

Drawn, bottom to top: map channels (kraken.raster.render colours); with `vectors`, the vector
map (every map feature's polyline or polygon in VECTOR_COLORS, stop signs as rings, the signal
states of the current step as dots at their stop points); ground-truth futures (white) and
histories (the type's colour, lighter) of the SDC, tracks_to_predict and objects of interest;
predicted modes (a colour per mode rank, with probabilities at the end points); agent boxes
filled by type with a heading tick; a scale bar; the legend.

A sample without rasters (meta.contents "vectors" only) gets its raster drawn again from its
vector map and agents (kraken.raster.from_vectors).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from kraken.format import RasterGeometry
from kraken.raster import Raster, xy_to_uv
from kraken.raster import render as render_raster
from kraken.raster.from_vectors import raster_from_sample_vectors
from kraken.raster.render import COLORS
from kraken.scene.codes import MapFeatureKind, ObjectType, SignalState

__all__ = [
    "render_sample",
    "sample_raster",
    "vector_map_in_pixels",
    "signal_color",
    "predictions_for_sample",
    "prediction_rows",
    "agent_box",
    "history_in_scene",
    "write_png",
    "scene_to_pixel",
    "MAP_LAYERS",
    "AGENT_COLORS",
    "LEGEND_WIDTH",
    "MODE_COLORS",
    "VECTOR_COLORS",
    "VECTOR_ORDER",
    "SIGNAL_COLORS",
]

MAP_LAYERS = ("road_area", "crosswalk", "speed_bump", "lane", "lane_available", "stop_sign")
AGENT_COLORS = {
    ObjectType.VEHICLE: COLORS["vehicle"],
    ObjectType.PEDESTRIAN: COLORS["pedestrian"],
    ObjectType.CYCLIST: COLORS["cyclist"],
    ObjectType.OTHER: (170, 170, 170),
}
FUTURE_COLOR = (255, 255, 255)
SDC_COLOR = (255, 255, 255)
# Predicted modes by rank of probability (most likely first).
MODE_COLORS = ((255, 60, 60), (255, 160, 40), (240, 230, 60), (120, 230, 120), (80, 200, 255), (200, 120, 255))
# The vector map, by MapFeatureKind name, bottom first: colours none of the raster layers use,
# so the polylines stay apart from the channels under them.
VECTOR_COLORS = {
    "driveway": (120, 200, 255),
    "crosswalk": (255, 235, 150),
    "speed_bump": (225, 175, 255),
    "road_edge": (255, 120, 70),
    "road_line": (255, 255, 140),
    "lane": (0, 255, 170),
    "stop_sign": (255, 90, 200),
}
VECTOR_ORDER = tuple(VECTOR_COLORS)
_POLYGON_KINDS = ("driveway", "crosswalk", "speed_bump")
# Signal states by what they tell a driver (ARROW_ and FLASHING_ states with their plain one).
SIGNAL_COLORS = {"stop": (255, 40, 40), "caution": (255, 215, 0), "go": (120, 255, 120), "unknown": (160, 160, 160)}
LEGEND_WIDTH = 240
_SHIFT = 4  # fractional bits for cv2 drawing: sub-pixel positions
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def scene_to_pixel(xy: np.ndarray, raster_angle: float, resolution: float, size: int, scale: float = 1.0) -> np.ndarray:
    """Scene-frame points (..., 2) -> continuous image coordinates (..., 2) as (u, v) * scale."""
    geometry = RasterGeometry(int(size), float(resolution), bool(raster_angle))
    return xy_to_uv(xy, np.zeros(2), raster_angle, geometry) * scale


def _cv(points: np.ndarray) -> np.ndarray:
    # OpenCV's integer coordinate c is the centre of pixel c: continuous u -> u - 0.5.
    return np.round((np.asarray(points) - 0.5) * (1 << _SHIFT)).astype(np.int32)


def _cv_point(point) -> tuple[int, int]:
    return tuple(int(v) for v in _cv(point))


def _lighter(color, amount=0.5):
    return tuple(int(c + (255 - c) * amount) for c in color)


def _polyline(image, pts, color, thickness):
    if len(pts) >= 2:
        cv2.polylines(image, [_cv(pts)], False, color, thickness, cv2.LINE_AA, _SHIFT)


def agent_box(current_row: np.ndarray) -> np.ndarray:
    x, y, h, _, _, length, width, _ = (float(v) for v in current_row)
    c, s = math.cos(h), math.sin(h)
    half = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], np.float64) * [length / 2, width / 2]
    return np.stack([x + c * half[:, 0] - s * half[:, 1], y + s * half[:, 0] + c * half[:, 1]], -1)


def history_in_scene(sample, i: int) -> np.ndarray:
    """Agent i's valid history positions in the scene frame (oldest first)."""
    x, y, h = (float(v) for v in sample.current[i, :3])
    local = sample.history[i, sample.history_valid[i], :2].astype(np.float64)
    c, s = math.cos(h), math.sin(h)
    return np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]], -1)


def sample_raster(sample) -> Raster:
    """The sample's raster: the stored one, or, when it holds none, drawn again from its vector
    map and agents (with the default lane width, stop-sign radius and unavailable states)."""
    if not sample.has_rasters:
        return raster_from_sample_vectors(sample)
    sample = sample.dense()
    return Raster(
        map=sample.raster_map,
        velocity=sample.raster_velocity,
        center=np.asarray(sample.meta["origin"], np.float64),
        angle=float(sample.meta["raster_angle"]),
    )


def signal_color(state: int) -> str:
    """The SIGNAL_COLORS key of a SignalState code: stop, caution, go or unknown."""
    if state not in SignalState._value2member_map_:
        return "unknown"
    name = SignalState(state).name
    return next((key for key in ("stop", "caution", "go") if name.endswith(key.upper())), "unknown")


def vector_map_in_pixels(sample, px, size: float) -> tuple[list[dict], list[dict]]:
    """The sample's map features and current signal states in image coordinates.

    Args:
      sample: a kraken.format.Sample holding a vector map.
      px: scene-frame points (..., 2) -> image coordinates (..., 2).
      size: the image side in the units px returns; features wholly outside it are left out.

    Returns:
      (features, signals). features: dicts with id, kind (a VECTOR_ORDER name), type (the
      kind's type code), closed (a polygon) and points float64 (n, 2), ordered by VECTOR_ORDER
      then map order, bottom first. signals: the last signal row (the current step): dicts with
      lane (feature id), state (SignalState code), color (a SIGNAL_COLORS key) and point (2,).

    Raises:
      ValueError: the sample holds no vector map.
    """
    roadgraph, signals = sample.roadgraph, sample.signals
    if roadgraph is None or signals is None:
        raise ValueError(
            f"sample {sample.scenario_id} should hold a vector map to draw, got meta.contents {list(sample.contents)}"
        )

    def reaches_image(points) -> bool:
        return len(points) > 0 and bool((points.max(0) >= 0).all() and (points.min(0) <= size).all())

    uv = px(roadgraph.points.values[:, :2])
    offsets = roadgraph.points.offsets
    features = []
    for kind in VECTOR_ORDER:
        for i in np.flatnonzero(roadgraph.kind == MapFeatureKind[kind.upper()]):
            points = uv[offsets[i] : offsets[i + 1]]
            if reaches_image(points):
                features.append(
                    {
                        "id": int(roadgraph.id[i]),
                        "kind": kind,
                        "type": int(roadgraph.type[i]),
                        "closed": kind in _POLYGON_KINDS,
                        "points": points,
                    }
                )
    now = slice(signals.lane.offsets[-2], signals.lane.offsets[-1]) if signals.num_steps else slice(0, 0)
    stops = px(signals.stop_point[now, :2])
    current = [
        {"lane": int(lane), "state": int(state), "color": signal_color(int(state)), "point": point}
        for lane, state, point in zip(signals.lane.values[now], signals.state[now], stops)
        if reaches_image(point[None])
    ]
    return features, current


def _draw_vector_map(image, features: list[dict], signals: list[dict], scale: int) -> None:
    # 8-connected one-pixel lines: every pixel of a polyline has its colour exactly, over any
    # channel, where anti-aliasing would blend it into the grey lanes under it.
    for kind in VECTOR_ORDER:
        mine = [f for f in features if f["kind"] == kind]
        if kind == "stop_sign":
            for f in mine:
                cv2.circle(
                    image, _cv_point(f["points"][0]), (2 + scale) << _SHIFT, VECTOR_COLORS[kind], 1, cv2.LINE_8, _SHIFT
                )
            continue
        lines = [_cv(f["points"]) for f in mine if len(f["points"]) >= 2]
        if lines:
            cv2.polylines(image, lines, kind in _POLYGON_KINDS, VECTOR_COLORS[kind], 1, cv2.LINE_8, _SHIFT)
    for s in signals:
        centre = _cv_point(s["point"])
        cv2.circle(image, centre, (scale + 2) << _SHIFT, (0, 0, 0), -1, cv2.LINE_8, _SHIFT)
        cv2.circle(image, centre, (scale + 1) << _SHIFT, SIGNAL_COLORS[s["color"]], -1, cv2.LINE_8, _SHIFT)


def _scale_bar(image, size_px: int, resolution: float, scale: float) -> None:
    target = size_px / 5 / scale * resolution  # about a fifth of the width, in metres
    metres = max(m for m in (5, 10, 20, 25, 50, 100, 200) if m <= max(target, 5))
    length = metres / resolution * scale
    h = image.shape[0]
    x0, y0 = 12, h - 16
    cv2.rectangle(image, (x0 - 6, y0 - 22), (int(x0 + length) + 8, y0 + 8), (0, 0, 0), -1)
    cv2.line(image, (x0, y0), (int(x0 + length), y0), (255, 255, 255), 3)
    for xe in (x0, int(x0 + length)):
        cv2.line(image, (xe, y0 - 6), (xe, y0 + 4), (255, 255, 255), 2)
    cv2.putText(image, f"{metres} m", (x0, y0 - 9), _FONT, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


def _legend(panel, title_lines, map_layers, predictions_note, has_modes, vectors) -> None:
    y = 22
    for line in title_lines:
        cv2.putText(panel, line, (10, y), _FONT, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        y += 18
    y += 6

    def swatch(color, label, kind="box"):
        nonlocal y
        if kind == "box":
            cv2.rectangle(panel, (12, y - 10), (30, y + 2), color, -1)
        elif kind == "outline":
            cv2.rectangle(panel, (12, y - 10), (30, y + 2), color, 2)
        elif kind == "dot":
            cv2.circle(panel, (21, y - 4), 5, color, -1, cv2.LINE_AA)
        else:
            cv2.line(panel, (10, y - 4), (32, y - 4), color, 2, cv2.LINE_AA)
        cv2.putText(panel, label, (40, y), _FONT, 0.42, (230, 230, 230), 1, cv2.LINE_AA)
        y += 18

    for code, color in AGENT_COLORS.items():
        swatch(color, code.name.lower())
    swatch(SDC_COLOR, "SDC (outline)", "outline")
    swatch(_lighter(AGENT_COLORS[ObjectType.VEHICLE]), "history (1.1 s)", "line")
    swatch(FUTURE_COLOR, "ground-truth future", "line")
    cv2.putText(panel, "P1 / P2", (8, y), _FONT, 0.4, (255, 255, 120), 1, cv2.LINE_AA)
    cv2.putText(panel, "to predict, difficulty", (70, y), _FONT, 0.42, (230, 230, 230), 1, cv2.LINE_AA)
    y += 18
    if has_modes:
        for rank, color in enumerate(MODE_COLORS):
            swatch(color, f"predicted mode #{rank + 1} (p)", "line")
    if predictions_note:
        cv2.putText(panel, predictions_note, (10, y), _FONT, 0.38, (255, 200, 120), 1, cv2.LINE_AA)
        y += 18
    if vectors:
        y += 6
        for kind, color in VECTOR_COLORS.items():
            swatch(color, f"{kind.replace('_', ' ')} (vector map)", "line")
        for key, color in SIGNAL_COLORS.items():
            swatch(color, f"signal {key} (now)", "dot")
    y += 6
    names = {
        "road_area": "road area",
        "crosswalk": "crosswalk",
        "speed_bump": "speed bump",
        "lane": "lane",
        "lane_available": "lane stopped (red light)",
        "stop_sign": "stop sign",
    }
    colors = {**COLORS, "lane_available": COLORS["unavailable"]}
    for layer in map_layers:
        if layer in names:
            swatch(colors[layer], names[layer])
        else:
            cv2.putText(panel, f"+ channel {layer}", (12, y), _FONT, 0.4, (200, 200, 200), 1, cv2.LINE_AA)
            y += 16


def render_sample(
    sample,
    *,
    channels=None,
    predictions=None,
    scale: int = 2,
    title: str | None = None,
    note: str | None = None,
    vectors: bool = False,
) -> np.ndarray:
    """Draws one sample.

    Args:
      sample: a kraken.format.Sample (its meta gives the raster geometry).
      channels: raster channel names to paint under the agents; None paints MAP_LAYERS.
      predictions: None, or (trajectory float (P, K, T, 2) in this sample's scene frame,
        probability float (P, K)) for the agents to draw modes of.
      scale: integer enlargement of the raster (nearest).
      title, note: first legend line (default: the scenario id), and a line about predictions.
      vectors: draw the sample's vector map over the raster channels.

    Returns:
      uint8 (S * scale, S * scale + LEGEND_WIDTH, 3) RGB image.

    Raises:
      ValueError: an unknown channel name, scale < 1, or `vectors` for a sample without a
        vector map.
    """
    if int(scale) != scale or scale < 1:
        raise ValueError(f"scale should be a positive integer, got {scale!r}")
    layers = tuple(MAP_LAYERS if channels is None else channels)
    base = render_raster(sample_raster(sample), layers)
    size, resolution = base.shape[0], sample.geometry.resolution
    image = np.ascontiguousarray(cv2.resize(base, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST))
    angle = float(sample.meta["raster_angle"])

    def px(xy):
        return scene_to_pixel(xy, angle, resolution, size, scale)

    if vectors:
        _draw_vector_map(image, *vector_map_in_pixels(sample, px, size * scale), scale)
    interesting = np.flatnonzero(sample.is_sdc | sample.is_predict | sample.is_interest)
    line = max(1, scale // 2 + 1)
    if sample.has_future:
        for i in interesting:
            _polyline(image, px(sample.future[i, sample.future_valid[i], :2]), FUTURE_COLOR, line)
    for i in interesting:
        color = _lighter(AGENT_COLORS.get(int(sample.type[i]), AGENT_COLORS[ObjectType.OTHER]))
        _polyline(image, px(history_in_scene(sample, i)), color, line)
    mode_labels = []
    if predictions is not None:
        trajectory, probability = predictions
        for p in range(len(trajectory)):
            order = np.argsort(-probability[p])
            for rank, k in enumerate(order[::-1]):  # least likely first: the best on top
                real_rank = len(order) - 1 - rank
                pts = px(trajectory[p, k])
                _polyline(image, pts, MODE_COLORS[real_rank % len(MODE_COLORS)], line)
                cv2.circle(
                    image, tuple(int(v) for v in pts[-1]), line + 1, MODE_COLORS[real_rank % len(MODE_COLORS)], -1
                )
                if real_rank < 3:
                    mode_labels.append((pts[-1], f"{probability[p, k]:.2f}", MODE_COLORS[real_rank % len(MODE_COLORS)]))
    for i in range(sample.num_agents):
        color = AGENT_COLORS.get(int(sample.type[i]), AGENT_COLORS[ObjectType.OTHER])
        corners = px(agent_box(sample.current[i]))
        centre = px(sample.current[i, :2])
        extent = float(np.max(np.ptp(corners, axis=0)))
        if extent < 4:  # smaller than a few pixels: a dot shows it better
            cv2.circle(image, tuple(int(v) for v in centre), 2, color, -1)
        else:
            # Outline first, then the fill: the outline shows as a halo and never hides the box's
            # colour, even for boxes a few pixels wide.
            edge = (
                SDC_COLOR
                if sample.is_sdc[i]
                else (_lighter(color, 0.6) if i in interesting else tuple(c // 2 for c in color))
            )
            cv2.polylines(image, [_cv(corners)], True, edge, 3 if i in interesting else 2, cv2.LINE_AA, _SHIFT)
            cv2.fillConvexPoly(image, _cv(corners), color, cv2.LINE_AA, _SHIFT)
            front = (corners[0] + corners[1]) / 2
            # The tick starts away from the centre, so the box's centre keeps its type colour.
            start = centre + (front - centre) * 0.5
            cv2.line(image, tuple(_cv(start)), tuple(_cv(front)), (255, 255, 255), 1, cv2.LINE_AA, _SHIFT)
        if sample.is_predict[i]:
            # Which agents the benchmark scores, with their difficulty.
            cv2.putText(
                image,
                f"P{int(sample.difficulty[i])}",
                (int(centre[0]) + 6, int(centre[1]) + 14),
                _FONT,
                0.4,
                (255, 255, 120),
                1,
                cv2.LINE_AA,
            )
    for (u, v), text, color in mode_labels:
        cv2.putText(image, text, (int(u) + 4, int(v) - 4), _FONT, 0.38, color, 1, cv2.LINE_AA)
    _scale_bar(image, size * scale, resolution, scale)
    panel = np.full((image.shape[0], LEGEND_WIDTH, 3), 24, np.uint8)
    meta = sample.meta
    lines = [
        title or sample.scenario_id,
        f"{meta.get('split', '')}  {sample.num_agents} agents",
        f"{int(sample.is_predict.sum())} to predict, {int(sample.is_interest.sum())} of interest",
        "north up" if abs(angle) < 1e-9 else f"rotated {math.degrees(angle):.1f} deg (SDC to the right)",
    ]
    _legend(panel, lines, layers, note, predictions is not None and len(predictions[0]) > 0, vectors)
    return np.concatenate([image, panel], axis=1)


def write_png(path: str, image: np.ndarray) -> None:
    """Writes an RGB image as PNG.

    Raises:
      ValueError: OpenCV could not write `path`.
    """
    if not cv2.imwrite(str(path), np.ascontiguousarray(image[:, :, ::-1])):
        raise ValueError(f"-o should be a writable .png path, got {path!r}: OpenCV could not write it")


def predictions_for_sample(predictions, sample):
    """(trajectory (P, K, T, 2) in the sample's scene frame, probability (P, K)) of a
    kraken.format.predictions.Predictions for this sample's agents, and a note for the legend;
    (None, note) when the file has no rows for this scene."""
    sid = sample.scenario_id
    rows = prediction_rows(predictions, sample)
    if rows is None:
        return None, f"no predictions for {sid}"
    si = predictions.scenario_ids.index(sid)
    shift = predictions.origin[si] - np.asarray(sample.meta["origin"], np.float64)
    trajectory = predictions.trajectory[rows].astype(np.float64) + shift
    name = (predictions.model or {}).get("name", "")
    return (trajectory, predictions.probability[rows]), f"{len(rows)} agents predicted{' by ' + name if name else ''}"


def prediction_rows(predictions, sample) -> np.ndarray | None:
    """Rows of a Predictions for this sample's agents (int64, file order), or None when the file
    does not list the scene."""
    if sample.scenario_id not in predictions.scenario_ids:
        return None
    si = predictions.scenario_ids.index(sample.scenario_id)
    return np.flatnonzero((predictions.scenario_index == si) & np.isin(predictions.object_id, sample.id))
