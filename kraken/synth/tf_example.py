"""A `Scene` to WOMD tf.Example bytes, following Waymo's Scenario -> tf.Example conversion.

The rules are those of waymo_open_dataset/data_conversion/scenario_conversion.cc with the
default MotionExampleConversionConfig (read there; implemented here in numpy, not copied):

- Agents: 128 slots. The modeled agents are the tracks_to_predict valid at the current step
  (at most 8), sorted by id; then context agents: those valid at the current step by distance
  to the SDC, then the others by their number of valid states (descending); the rest padded
  with -1. Every slot has id, type (floats), is_sdc, is_context, tracks_to_predict,
  difficulty_level, objects_of_interest, and per step of the past (10), current (1) and
  future (80) windows x, y, z, length, width, height, velocity_x, velocity_y, speed,
  bbox_yaw, vel_yaw, valid and timestamp_micros; an invalid state is -1 everywhere but
  valid (0). Steps are counted back from step 90, so an 11-step (testing) scene has an
  all-invalid future.
- Roadgraph: lanes, road lines, stop signs, crosswalks, speed bumps, road edges, then any
  other kind, in map order within a kind. Polylines are resampled every 1.0 m from a 0.5 m
  source spacing (linear on the first and last segment, Catmull-Rom cubic inside), then the
  last point is added unless within 1 cm; polygons are sampled every 1.0 m along each side
  and closed by repeating the first point. Direction is the unit vector to the next sample,
  0 for a feature's last. Samples stop at `max_roadgraph_samples`; the rest is padding (-1,
  valid 0). Type codes: lanes 0-3, road lines 5-13, road edges 14-16, stop sign 17,
  crosswalk 18, speed bump 19, driveway 20.
- Signals: 16 slots per step (x, y, z, state, id, valid), -1 where absent.

Features are written in key order (the C++ writer's hash-map order is arbitrary; readers must
not care), every list packed.
"""

from __future__ import annotations

import numpy as np

from kraken.scene import MapFeatureKind, ObjectType, Scene
from kraken.scene.timeline import FUTURE_STEPS, HISTORY_STEPS
from kraken.womd import wire
from kraken.womd.tf_example import INVALID, ROADGRAPH_KIND_TYPES, ROADGRAPH_TYPE_OFFSET

__all__ = ["tf_example_bytes_from_scene", "tf_example_features_from_scene", "example_bytes_from_features"]

MAX_AGENTS = 128
MAX_MODELED = 8
MAX_ROADGRAPH_SAMPLES = 30000
SOURCE_SPACING = 0.5
POLYLINE_SPACING = 1.0
POLYGON_SPACING = 1.0
MAX_SIGNALS = 16
PRIORITY = (
    MapFeatureKind.LANE,
    MapFeatureKind.ROAD_LINE,
    MapFeatureKind.STOP_SIGN,
    MapFeatureKind.CROSSWALK,
    MapFeatureKind.SPEED_BUMP,
    MapFeatureKind.ROAD_EDGE,
)
POLYGON_KINDS = (MapFeatureKind.CROSSWALK, MapFeatureKind.SPEED_BUMP, MapFeatureKind.DRIVEWAY)


def _agent_order(scene: Scene) -> tuple[list, int]:
    """Rows of scene.tracks for the 128 slots (None = padding) by the conversion's rules, and
    the number of modeled agents (the first slots)."""
    tracks, cur = scene.tracks, scene.current_time_index
    valid_now = tracks.valid[:, cur]
    modeled = []
    for row in scene.tracks_to_predict.tolist():
        if valid_now[row] and row not in modeled and len(modeled) < MAX_MODELED:
            modeled.append(row)
    if not modeled:
        raise ValueError(
            f"scene {scene.scenario_id}: no tracks_to_predict valid at the current step "
            "(Waymo's conversion refuses such a scenario)"
        )
    modeled.sort(key=lambda r: int(tracks.id[r]))
    sdc = scene.sdc_track_index
    dist = np.hypot(tracks.x[:, cur] - tracks.x[sdc, cur], tracks.y[:, cur] - tracks.y[sdc, cur])
    counts = tracks.valid.sum(axis=1)
    context = [r for r in range(tracks.num_tracks) if r not in modeled]
    context.sort(key=lambda r: (0, float(dist[r])) if valid_now[r] else (1, -int(counts[r])))
    slots = modeled + context[: MAX_AGENTS - len(modeled)]
    return slots + [None] * (MAX_AGENTS - len(slots)), len(modeled)


def _micros(seconds: np.ndarray) -> np.ndarray:
    # float32 seconds times 1e6 in double, truncated to int64 (C++ implicit conversion).
    return np.trunc(seconds.astype(np.float32).astype(np.float64) * 1e6).astype(np.int64)


def _state_features(scene: Scene, out: dict) -> None:
    tracks = scene.tracks
    slots, num_modeled = _agent_order(scene)
    rows = np.array([-1 if r is None else r for r in slots], np.int64)
    real = rows >= 0
    safe = np.where(real, rows, 0)
    steps = HISTORY_STEPS + FUTURE_STEPS
    last = steps - 1
    t_index = last - (steps - 1 - np.arange(steps))  # scenario step of each window step
    exists = t_index < tracks.num_steps
    t_safe = np.minimum(t_index, tracks.num_steps - 1)
    valid = (
        real[:, None]
        & exists[None, :]
        & tracks.valid[safe][:, t_safe]
        & (tracks.object_type[safe] != ObjectType.UNSET)[:, None]
    )

    def per_step(values, dtype=np.float32):
        v = values[safe][:, t_safe].astype(dtype)
        return np.where(valid, v, np.array(INVALID, dtype))

    vx = tracks.vx[safe][:, t_safe]
    vy = tracks.vy[safe][:, t_safe]
    ts = scene.timestamps[t_safe]
    fields = {
        "x": per_step(tracks.x),
        "y": per_step(tracks.y),
        "z": per_step(tracks.z),
        "width": per_step(tracks.width),
        "length": per_step(tracks.length),
        "height": per_step(tracks.height),
        "velocity_x": per_step(tracks.vx),
        "velocity_y": per_step(tracks.vy),
        "speed": np.where(valid, np.sqrt(vx * vx + vy * vy), np.float32(INVALID)).astype(np.float32),
        "bbox_yaw": per_step(tracks.heading),
        "vel_yaw": np.where(valid, np.arctan2(vy.astype(np.float64), vx.astype(np.float64)), INVALID).astype(
            np.float32
        ),
        "valid": valid.astype(np.int64),
        "timestamp_micros": np.where(valid & exists[None, :], _micros(ts)[None, :], INVALID).astype(np.int64),
    }
    windows = {
        "past": slice(0, HISTORY_STEPS - 1),
        "current": slice(HISTORY_STEPS - 1, HISTORY_STEPS),
        "future": slice(HISTORY_STEPS, steps),
    }
    for window, cols in windows.items():
        for name, values in fields.items():
            out[f"state/{window}/{name}"] = values[:, cols].reshape(-1)
    ids = tracks.id[safe].astype(np.float32)
    out["state/id"] = np.where(real, ids, np.float32(INVALID)).astype(np.float32)
    out["state/type"] = np.where(real, tracks.object_type[safe].astype(np.float32), np.float32(INVALID)).astype(
        np.float32
    )
    slot_index = np.arange(MAX_AGENTS)
    is_context = slot_index >= num_modeled
    difficulty = np.zeros(tracks.num_tracks, np.int64)
    for row, level in reversed(list(zip(scene.tracks_to_predict.tolist(), scene.difficulty.tolist()))):
        difficulty[row] = level  # the first tracks_to_predict entry of a track wins
    interest = np.isin(tracks.id, scene.objects_of_interest)

    def flag(values):
        return np.where(real, values, INVALID).astype(np.int64)

    out["state/is_sdc"] = flag(rows == scene.sdc_track_index)
    out["state/is_context"] = flag(is_context)
    out["state/tracks_to_predict"] = flag(~is_context)
    out["state/difficulty_level"] = flag(difficulty[safe])
    out["state/objects_of_interest"] = flag(interest[safe])


def _directions(points: np.ndarray) -> np.ndarray:
    out = np.zeros_like(points)
    if len(points) > 1:
        d = points[1:] - points[:-1]
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        out[:-1] = np.divide(d, norm, out=np.zeros_like(d), where=norm > 0)
    return out


def _polyline_samples(pts: np.ndarray, budget: int) -> np.ndarray:
    """AddInterpolatedRoadGraphSamples: at most `budget` points."""
    m = len(pts)
    if m == 0 or budget <= 0:
        return np.zeros((0, 3))
    candidates = np.arange(int((m - 1) * SOURCE_SPACING / POLYLINE_SPACING) + 2)
    k_max = int(np.sum((candidates * POLYLINE_SPACING / SOURCE_SPACING).astype(np.int64) < m - 1))
    k = np.arange(min(k_max, budget))
    distance = k * POLYLINE_SPACING
    left = (distance / SOURCE_SPACING).astype(np.int64)
    alpha = ((distance - left * SOURCE_SPACING) / SOURCE_SPACING)[:, None]
    linear = (left < 1) | (left > m - 3)
    out = np.empty((len(k), 3))
    lo = left[linear]
    out[linear] = pts[lo] + alpha[linear] * (pts[lo + 1] - pts[lo])
    s = left[~linear]
    if len(s):
        p0, p1, p2, p3 = pts[s - 1], pts[s], pts[s + 1], pts[s + 2]
        a = 0.5 * (-p0 + 3.0 * p1 - 3.0 * p2 + p3)
        b = 0.5 * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3)
        c = 0.5 * (-p0 + p2)
        t = alpha[~linear]
        out[~linear] = p1 + t * (c + t * (b + t * a))
    if len(out) < budget and (len(out) == 0 or np.sum((pts[-1] - out[-1]) ** 2) > 0.01**2):
        out = np.concatenate([out, pts[-1:]])
    return out


def _polygon_samples(pts: np.ndarray, budget: int) -> np.ndarray:
    """AddPolygonSamples: each side sampled (its end excluded), then the first point again."""
    m = len(pts)
    if m == 0 or budget <= 0:
        return np.zeros((0, 3))
    out = []
    sides = [(pts[i], pts[i + 1]) for i in range(m - 1)] + [(pts[m - 1], pts[0])]
    for i, (start, end) in enumerate(sides):
        if len(out) >= budget:
            if i < m - 1:
                break
            continue
        ray = end - start
        n = max(int(1 + np.sqrt(np.dot(ray, ray)) / POLYGON_SPACING), 2)
        for j in range(n - 1):
            if len(out) >= budget:
                break
            out.append(start + ray * float(j) / (n - 1))
    if len(out) < budget:
        out.append(pts[0])
    return np.array(out, np.float64).reshape(-1, 3)


def _type_code(kind: int, sub_type: int) -> int:
    lo, hi = ROADGRAPH_KIND_TYPES[MapFeatureKind(kind)]
    code = sub_type + ROADGRAPH_TYPE_OFFSET.get(MapFeatureKind(kind), lo)
    return code if lo <= code <= hi else INVALID


def _roadgraph_features(scene: Scene, out: dict, max_samples: int) -> None:
    rg = scene.roadgraph
    order = [r for kind in PRIORITY for r in np.flatnonzero(rg.kind == int(kind)).tolist()]
    order += [r for r in range(rg.num_features) if int(rg.kind[r]) not in set(map(int, PRIORITY))]
    xyz, direction, ids, types = [], [], [], []
    used = 0
    for row in order:
        if used >= max_samples:
            break
        pts = rg.points.row(row)
        kind = int(rg.kind[row])
        if kind in map(int, POLYGON_KINDS):
            samples = _polygon_samples(pts, max_samples - used)
        else:
            samples = _polyline_samples(pts, max_samples - used)
        if not len(samples):
            continue
        used += len(samples)
        xyz.append(samples)
        direction.append(_directions(samples))
        ids.append(np.full(len(samples), int(rg.id[row]), np.int64))
        types.append(np.full(len(samples), _type_code(kind, int(rg.type[row])), np.int64))
    pad = max_samples - used
    xyz.append(np.full((pad, 3), INVALID, np.float64))
    direction.append(np.full((pad, 3), INVALID, np.float64))
    ids.append(np.full(pad, INVALID, np.int64))
    types.append(np.full(pad, INVALID, np.int64))
    out["roadgraph_samples/xyz"] = np.concatenate(xyz).astype(np.float32).reshape(-1)
    out["roadgraph_samples/dir"] = np.concatenate(direction).astype(np.float32).reshape(-1)
    out["roadgraph_samples/id"] = np.concatenate(ids)
    out["roadgraph_samples/type"] = np.concatenate(types)
    out["roadgraph_samples/valid"] = np.concatenate([np.ones(used, np.int64), np.zeros(pad, np.int64)])


def _signal_features(scene: Scene, out: dict) -> None:
    sig = scene.signals
    steps = HISTORY_STEPS + FUTURE_STEPS
    shape = (steps, MAX_SIGNALS)
    x, y, z = (np.full(shape, INVALID, np.float32) for _ in range(3))
    state, lane, valid = np.full(shape, INVALID, np.int64), np.full(shape, INVALID, np.int64), np.zeros(shape, np.int64)
    micros = np.full(steps, INVALID, np.int64)
    stamps = _micros(scene.timestamps)
    for t in range(min(steps, sig.num_steps)):
        a, b = int(sig.lane.offsets[t]), int(sig.lane.offsets[t + 1])
        n = min(b - a, MAX_SIGNALS)
        if t < len(stamps):
            micros[t] = stamps[t]
        x[t, :n], y[t, :n], z[t, :n] = sig.stop_point[a : a + n].T.astype(np.float32)
        state[t, :n] = sig.state[a : a + n]
        lane[t, :n] = sig.lane.values[a : a + n]
        valid[t, :n] = 1
    windows = {
        "past": slice(0, HISTORY_STEPS - 1),
        "current": slice(HISTORY_STEPS - 1, HISTORY_STEPS),
        "future": slice(HISTORY_STEPS, steps),
    }
    for window, rows in windows.items():
        prefix = f"traffic_light_state/{window}/"
        for name, values in (("x", x), ("y", y), ("z", z), ("state", state), ("id", lane), ("valid", valid)):
            out[prefix + name] = values[rows].reshape(-1)
        out[prefix + "timestamp_micros"] = micros[rows]


def tf_example_features_from_scene(scene: Scene, *, max_roadgraph_samples: int = MAX_ROADGRAPH_SAMPLES) -> dict:
    """The features of the scene's tf.Example: key -> flat float32 / int64 array or [bytes].

    Raises:
      ValueError: the scene has no tracks_to_predict valid at the current step, or its SDC
        index is out of range (Waymo's conversion refuses both).
    """
    if not 0 <= scene.sdc_track_index < scene.tracks.num_tracks:
        raise ValueError(f"scene {scene.scenario_id}: sdc_track_index {scene.sdc_track_index} is out of range")
    if scene.current_time_index != HISTORY_STEPS - 1:
        raise ValueError(
            f"scene {scene.scenario_id}: current_time_index should be {HISTORY_STEPS - 1} for the "
            f"tf.Example windows, got {scene.current_time_index}"
        )
    out = {"scenario/id": [scene.scenario_id.encode("utf-8")]}
    _roadgraph_features(scene, out, max_roadgraph_samples)
    _signal_features(scene, out)
    _state_features(scene, out)
    return out


def example_bytes_from_features(features: dict) -> bytes:
    """Serializes features (key -> float32 array, int64 array or list of bytes) as a tf.train.Example,
    keys in sorted order, lists packed."""
    entries = []
    for key in sorted(features):
        value = features[key]
        if isinstance(value, list):
            payload = wire.len_field(1, b"".join(wire.len_field(1, v) for v in value))
        elif value.dtype == np.float32:
            payload = wire.len_field(2, wire.len_field(1, value.astype("<f4").tobytes()))
        elif value.dtype == np.int64:
            payload = wire.len_field(3, wire.len_field(1, wire.encode_packed_varints(value)))
        else:
            raise ValueError(f"feature {key!r} should be float32, int64 or a list of bytes, got {value.dtype}")
        entries.append(wire.len_field(1, wire.len_field(1, key.encode("utf-8")) + wire.len_field(2, payload)))
    return wire.len_field(1, b"".join(entries))


def tf_example_bytes_from_scene(scene: Scene, *, max_roadgraph_samples: int = MAX_ROADGRAPH_SAMPLES) -> bytes:
    """The serialized tf.train.Example Waymo's conversion makes of the scene (see the module docstring)."""
    return example_bytes_from_features(
        tf_example_features_from_scene(scene, max_roadgraph_samples=max_roadgraph_samples)
    )
