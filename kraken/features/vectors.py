"""Scene -> the sample's vector map: every map feature and the history's signal states in the
scene frame, as map.ktb stores them (kraken.format.vector_map)."""

from __future__ import annotations

import dataclasses

import numpy as np

from kraken.errors import RecordError
from kraken.format.vector_map import dequantize_points, quantize_points
from kraken.scene import Ragged, RoadGraph, Scene, TrafficSignals

__all__ = ["vector_map_from_scene"]


def vector_map_from_scene(
    scene: Scene, origin: np.ndarray, history_steps: int, where: dict | None = None
) -> tuple[RoadGraph, TrafficSignals]:
    """The scene's RoadGraph and its signals of the `history_steps` steps up to the current
    one (oldest first; a step before the first or past the proto's last signal row is empty),
    shifted to the scene frame (x, y minus `origin`, z as is) and rounded to the stored 1 cm,
    so that a sample holds what its shard holds.

    Raises:
      RecordError: kind "out_of_range" for a point too far from the origin to store.
    """
    shift = np.array([origin[0], origin[1], 0.0])
    roadgraph = dataclasses.replace(
        scene.roadgraph,
        points=Ragged(
            scene.roadgraph.points.offsets, _scene_frame(scene.roadgraph.points.values, shift, "map_features", where)
        ),
    )
    signals = scene.signals
    now = scene.current_time_index
    rows = [t for t in range(now - history_steps + 1, now + 1)]
    kept = [
        np.arange(signals.lane.offsets[t], signals.lane.offsets[t + 1])
        if 0 <= t < signals.num_steps
        else np.zeros(0, np.int64)
        for t in rows
    ]
    take = np.concatenate(kept).astype(np.int64) if kept else np.zeros(0, np.int64)
    offsets = np.zeros(len(rows) + 1, np.int64)
    np.cumsum([len(k) for k in kept], out=offsets[1:])
    stop = _scene_frame(signals.stop_point[take], shift, "dynamic_map_states", where)
    return roadgraph, TrafficSignals(Ragged(offsets, signals.lane.values[take]), signals.state[take], stop)


def _scene_frame(points: np.ndarray, shift: np.ndarray, field: str, where: dict | None) -> np.ndarray:
    try:
        return dequantize_points(quantize_points(points - shift))
    except ValueError as err:
        raise RecordError("out_of_range", f"{field}: {err}", field=field, **(where or {})) from None
