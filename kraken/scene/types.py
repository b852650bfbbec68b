"""Typed scene model of one WOMD scenario: frozen dataclasses of numpy arrays, no I/O.

Every field keeps the dtype the Scenario proto gives it (doubles stay float64, floats stay
float32), so a decoded scene equals the proto value for value. Fields the proto leaves unset
read as the proto's default (0, False), as the official parser reports them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Ragged", "Tracks", "RoadGraph", "ROADGRAPH_LINKS", "TrafficSignals", "Scene"]

# RoadGraph's link fields (Ragged int64, one row a feature) and the columns of each entry: a
# feature id alone, a LaneNeighbor (5) or a BoundarySegment (4).
ROADGRAPH_LINKS = {
    "entry_lanes": (),
    "exit_lanes": (),
    "stop_sign_lanes": (),
    "left_neighbors": (5,),
    "right_neighbors": (5,),
    "left_boundaries": (4,),
    "right_boundaries": (4,),
}


def _check(name: str, value: np.ndarray, dtype, shape: tuple) -> None:
    """Raises ValueError unless `value` is an ndarray of `dtype` whose shape matches `shape`.

    `shape` holds ints or None (any length on that axis).
    """
    if not isinstance(value, np.ndarray):
        raise ValueError(f"{name} should be a numpy array, got {type(value).__name__}")
    if value.dtype != np.dtype(dtype):
        raise ValueError(f"{name} should have dtype {np.dtype(dtype)}, got {value.dtype}")
    if value.ndim != len(shape) or any(s is not None and s != v for s, v in zip(shape, value.shape)):
        want = tuple("*" if s is None else s for s in shape)
        raise ValueError(f"{name} should have shape {want}, got {value.shape}")


@dataclasses.dataclass(frozen=True)
class Ragged:
    """A list of variable-length rows stored as CSR: row i is values[offsets[i]:offsets[i+1]].

    Attributes:
      offsets: int64 (num_rows + 1,), starts at 0, non-decreasing, ends at len(values).
      values: (offsets[-1], ...) any dtype; trailing axes are per-item columns.
    """

    offsets: np.ndarray
    values: np.ndarray

    @property
    def num_rows(self) -> int:
        return len(self.offsets) - 1

    def row(self, i: int) -> np.ndarray:
        return self.values[self.offsets[i] : self.offsets[i + 1]]

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def validate(self, name: str, num_rows: int, dtype, item_shape: tuple = ()) -> None:
        _check(f"{name}.offsets", self.offsets, np.int64, (num_rows + 1,))
        _check(f"{name}.values", self.values, dtype, (None, *item_shape))
        if self.offsets[0] != 0 or self.offsets[-1] != len(self.values):
            raise ValueError(
                f"{name}.offsets should run from 0 to {len(self.values)}, got {self.offsets[0]}..{self.offsets[-1]}"
            )
        if (self.offsets[1:] < self.offsets[:-1]).any():
            raise ValueError(f"{name}.offsets should be non-decreasing")

    @classmethod
    def from_rows(cls, rows, dtype, item_shape: tuple = ()) -> Ragged:
        """Builds a Ragged from a sequence of array-likes (a convenience for tests and synth)."""
        lengths = [len(r) for r in rows]
        offsets = np.zeros(len(rows) + 1, np.int64)
        np.cumsum(lengths, out=offsets[1:])
        if rows and offsets[-1]:
            values = np.concatenate([np.asarray(r, dtype).reshape(-1, *item_shape) for r in rows])
        else:
            values = np.zeros((0, *item_shape), dtype)
        return cls(offsets, values)


@dataclasses.dataclass(frozen=True)
class Tracks:
    """Object tracks over the scenario's steps; arrays are (num_tracks, num_steps) unless noted.

    Units are metres, radians and metres per second in the global (map) frame.

    Attributes:
      id: int32 (num_tracks,) Track.id, unique within a scenario.
      object_type: int8 (num_tracks,) ObjectType code.
      x, y, z: float64 box centre (ObjectState.center_x/y/z).
      length, width, height: float32 box size.
      heading: float32 yaw of the box, counter-clockwise from +x.
      vx, vy: float32 velocity.
      valid: bool, whether the state was observed.
    """

    id: np.ndarray
    object_type: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray

    FLOAT64_FIELDS = ("x", "y", "z")
    FLOAT32_FIELDS = ("length", "width", "height", "heading", "vx", "vy")

    @property
    def num_tracks(self) -> int:
        return len(self.id)

    @property
    def num_steps(self) -> int:
        return self.valid.shape[1]

    @property
    def xy(self) -> np.ndarray:
        """float64 (num_tracks, num_steps, 2)."""
        return np.stack([self.x, self.y], axis=-1)

    def validate(self) -> None:
        n = len(self.id) if isinstance(self.id, np.ndarray) else None
        _check("tracks.id", self.id, np.int32, (None,))
        _check("tracks.object_type", self.object_type, np.int8, (n,))
        _check("tracks.valid", self.valid, np.bool_, (n, None))
        steps = self.valid.shape[1]
        for name in self.FLOAT64_FIELDS:
            _check(f"tracks.{name}", getattr(self, name), np.float64, (n, steps))
        for name in self.FLOAT32_FIELDS:
            _check(f"tracks.{name}", getattr(self, name), np.float32, (n, steps))


@dataclasses.dataclass(frozen=True)
class RoadGraph:
    """The scenario's static map: one row per MapFeature, points flattened into one array.

    Per-feature arrays are (num_features,). Ragged members have one row per feature (empty for
    kinds that do not carry that member).

    Attributes:
      id: int64 MapFeature.id.
      kind: int8 MapFeatureKind code (which member of the oneof is set).
      type: int8 LaneType, RoadLineType or RoadEdgeType code; 0 for the other kinds.
      points: Ragged of float64 (x, y, z) in metres, global frame: the lane, road line or road
        edge polyline; the crosswalk, speed bump or driveway polygon; a stop sign's position.
      speed_limit_mph: float64 LaneCenter.speed_limit_mph; 0 for other kinds.
      interpolating: bool LaneCenter.interpolating.
      entry_lanes, exit_lanes: Ragged int64 feature ids (lanes only).
      stop_sign_lanes: Ragged int64 ids of the lanes a stop sign controls.
      left_neighbors, right_neighbors: Ragged int64 (feature_id, self_start_index,
        self_end_index, neighbor_start_index, neighbor_end_index) per LaneNeighbor. The
        neighbours' own nested boundary lists are not kept (they repeat the lane boundaries).
      left_boundaries, right_boundaries: Ragged int64 (lane_start_index, lane_end_index,
        boundary_feature_id, boundary_type) per BoundarySegment.
    """

    id: np.ndarray
    kind: np.ndarray
    type: np.ndarray
    points: Ragged
    speed_limit_mph: np.ndarray
    interpolating: np.ndarray
    entry_lanes: Ragged
    exit_lanes: Ragged
    stop_sign_lanes: Ragged
    left_neighbors: Ragged
    right_neighbors: Ragged
    left_boundaries: Ragged
    right_boundaries: Ragged

    @property
    def num_features(self) -> int:
        return len(self.id)

    @property
    def num_points(self) -> int:
        return len(self.points.values)

    def validate(self) -> None:
        _check("roadgraph.id", self.id, np.int64, (None,))
        n = len(self.id)
        _check("roadgraph.kind", self.kind, np.int8, (n,))
        _check("roadgraph.type", self.type, np.int8, (n,))
        _check("roadgraph.speed_limit_mph", self.speed_limit_mph, np.float64, (n,))
        _check("roadgraph.interpolating", self.interpolating, np.bool_, (n,))
        self.points.validate("roadgraph.points", n, np.float64, (3,))
        for name, columns in ROADGRAPH_LINKS.items():
            getattr(self, name).validate(f"roadgraph.{name}", n, np.int64, columns)


@dataclasses.dataclass(frozen=True)
class TrafficSignals:
    """Traffic-signal lane states: one row per step of the scenario (DynamicMapState).

    Attributes:
      lane: Ragged int64, per step the controlled lanes' feature ids.
      state: int8 (num_entries,) SignalState code, aligned with lane.values.
      stop_point: float64 (num_entries, 3) stop line point (x, y, z), global frame.
    """

    lane: Ragged
    state: np.ndarray
    stop_point: np.ndarray

    @property
    def num_steps(self) -> int:
        return self.lane.num_rows

    def validate(self) -> None:
        self.lane.validate("signals.lane", self.lane.num_rows, np.int64)
        m = len(self.lane.values)
        _check("signals.state", self.state, np.int8, (m,))
        _check("signals.stop_point", self.stop_point, np.float64, (m, 3))


@dataclasses.dataclass(frozen=True)
class Scene:
    """One WOMD scenario.

    Attributes:
      scenario_id: the Scenario.scenario_id string.
      timestamps: float64 (num_steps,) seconds from the first step.
      current_time_index: index of the "current" step (10 in WOMD).
      sdc_track_index: row of `tracks` that is the self-driving car.
      tracks: object tracks over num_steps (91, or 11 in the testing split).
      roadgraph: static map features.
      signals: traffic-signal lane states per step (as many rows as the proto has).
      tracks_to_predict: int32 (num_predict,) rows of `tracks` to predict.
      difficulty: int8 (num_predict,) Difficulty code of each tracks_to_predict entry.
      objects_of_interest: int32 (num_interest,) Track ids (not rows) of interacting objects.
    """

    scenario_id: str
    timestamps: np.ndarray
    current_time_index: int
    sdc_track_index: int
    tracks: Tracks
    roadgraph: RoadGraph
    signals: TrafficSignals
    tracks_to_predict: np.ndarray
    difficulty: np.ndarray
    objects_of_interest: np.ndarray

    @property
    def num_steps(self) -> int:
        return len(self.timestamps)

    def validate(self) -> None:
        """Checks dtypes and shapes of every array; raises ValueError naming the field."""
        if not isinstance(self.scenario_id, str):
            raise ValueError(f"scenario_id should be a str, got {type(self.scenario_id).__name__}")
        _check("timestamps", self.timestamps, np.float64, (None,))
        self.tracks.validate()
        if self.tracks.num_steps != len(self.timestamps):
            raise ValueError(
                f"tracks should have {len(self.timestamps)} steps (one per timestamp), got {self.tracks.num_steps}"
            )
        self.roadgraph.validate()
        self.signals.validate()
        _check("tracks_to_predict", self.tracks_to_predict, np.int32, (None,))
        _check("difficulty", self.difficulty, np.int8, (len(self.tracks_to_predict),))
        _check("objects_of_interest", self.objects_of_interest, np.int32, (None,))
