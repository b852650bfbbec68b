"""The vector map of a sample (contract v5): map.ktb, and the fixed point it stores.

A sample's vector map is the scene's `RoadGraph` (every map feature, with every attribute the
Scenario proto gives it: kraken.scene.types) and its `TrafficSignals` for the H history steps,
both in the scene frame (global axes, origin meta.origin). map.ktb stores (KTB1, zstd):

    id int64 (M,), kind int8 (M,), type int8 (M,)          per map feature
    point_count int32 (M,)                                  points of each feature
    point_step_cm int16 or int32 (3, P)                     x, y, z increments from the previous
                                                            point of the feature, in POINT_UNIT
                                                            (int32 only when one does not fit
                                                            int16); 0 at a feature's first point
    point_jump_cm int32 or int64 (3, M0)                    at the first point of each feature
                                                            that has points: the increment from
                                                            the previous such feature's last
                                                            point (the origin for the first)
    speed_limit_mph float64 (M,), interpolating bool (M,)
    entry_lanes, exit_lanes, stop_sign_lanes int64 (n,)     with <name>_count int32 (M,)
    left_neighbors, right_neighbors int64 (n, 5)            with <name>_count int32 (M,)
    left_boundaries, right_boundaries int64 (n, 4)          with <name>_count int32 (M,)
    signal_count int32 (H,)                                 signal entries per history step
    signal_lane int64 (n,), signal_state int8 (n,)
    signal_stop_cm int32 (n, 3)                             stop point, POINT_UNIT

So the points are one running sum, over every feature in order, of the increments with the
jumps put in. Increments along a polyline are small and repeat (points ~0.5 m apart): stored
column by column they compress to ~1 byte a coordinate (real record: 19,636 points in 20 KB),
where float32 positions take 6, and one running sum decodes them (0.25 ms on the real record).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kraken.errors import FormatError
from kraken.scene.types import ROADGRAPH_LINKS, Ragged, RoadGraph, TrafficSignals

__all__ = [
    "POINT_UNIT",
    "POINT_SCALE",
    "STORED_MAP_ARRAYS",
    "quantize_points",
    "dequantize_points",
    "stored_map",
    "map_from_stored",
    "MapPoints",
    "MAP_POINT_ARRAYS",
    "point_increments",
    "map_points_from_stored",
]

POINT_UNIT = 0.01  # metres: 1 cm
POINT_SCALE = 100  # POINT_UNITs a metre: decoding divides by it (numcodecs' FixedScaleOffset does the same)
_I16, _I32 = np.iinfo(np.int16), np.iinfo(np.int32)


def quantize_points(points: np.ndarray) -> np.ndarray:
    """float metres (n, 3) -> int64 POINT_UNITs (ValueError beyond int32's range: 21,474 km)."""
    q = np.round(np.asarray(points, np.float64) * POINT_SCALE)
    if q.size and not (np.abs(q) <= _I32.max).all():
        raise ValueError(
            f"a point lies {float(np.abs(q).max()) * POINT_UNIT:.3g} m from the origin, beyond "
            f"{_I32.max * POINT_UNIT:.3g} m"
        )
    return q.astype(np.int64)


def dequantize_points(q: np.ndarray) -> np.ndarray:
    """int POINT_UNITs (n, 3), any memory layout -> C-ordered float64 metres (n, 3)."""
    out = np.empty(q.shape, np.float64)
    np.divide(q, POINT_SCALE, out=out)  # one pass, whatever q's layout (a transposed view as well)
    return out


def point_increments(q: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """int POINT_UNITs (P, 3) of features of `counts` points -> (point_step_cm int16 or int32
    (3, P), point_jump_cm int32 or int64 (3, M0)), as map.ktb stores them (module docstring)."""
    offsets = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    firsts = offsets[:-1][counts > 0]
    step = np.diff(q.astype(np.int64), axis=0, prepend=np.zeros((1, 3), np.int64))
    jump = step[firsts]
    step[firsts] = 0
    return (
        np.ascontiguousarray(step.T.astype(_smallest(step, np.int16, np.int32))),
        np.ascontiguousarray(jump.T.astype(_smallest(jump, np.int32, np.int64))),
    )


def stored_map(roadgraph: RoadGraph, signals: TrafficSignals) -> dict[str, np.ndarray]:
    """The arrays of map.ktb (module docstring) for a scene-frame roadgraph and signals."""
    counts = roadgraph.points.lengths
    step, jump = point_increments(quantize_points(roadgraph.points.values), counts)
    out = {
        "id": roadgraph.id,
        "kind": roadgraph.kind,
        "type": roadgraph.type,
        "point_count": counts.astype(np.int32),
        "point_step_cm": step,
        "point_jump_cm": jump,
        "speed_limit_mph": roadgraph.speed_limit_mph,
        "interpolating": roadgraph.interpolating,
    }
    for name in ROADGRAPH_LINKS:
        ragged = getattr(roadgraph, name)
        out[f"{name}_count"] = ragged.lengths.astype(np.int32)
        out[name] = ragged.values
    out["signal_count"] = signals.lane.lengths.astype(np.int32)
    out["signal_lane"] = signals.lane.values
    out["signal_state"] = signals.state
    out["signal_stop_cm"] = quantize_points(signals.stop_point).astype(np.int32)
    return out


def _smallest(values: np.ndarray, small, large):
    info = np.iinfo(small)
    return small if values.size == 0 or (values.min() >= info.min and values.max() <= info.max) else large


_STORED_DTYPES = {
    "id": "<i8",
    "kind": "|i1",
    "type": "|i1",
    "point_count": "<i4",
    "speed_limit_mph": "<f8",
    "interpolating": "|b1",
    "signal_count": "<i4",
    "signal_lane": "<i8",
    "signal_state": "|i1",
    "signal_stop_cm": "<i4",
    **{name: "<i8" for name in ROADGRAPH_LINKS},
    **{f"{name}_count": "<i4" for name in ROADGRAPH_LINKS},
}
STORED_MAP_ARRAYS = (*_STORED_DTYPES, "point_step_cm", "point_jump_cm")


def _offsets(counts: np.ndarray, total: int, where: str, name: str) -> np.ndarray:
    offsets = np.zeros(len(counts) + 1, np.int64)
    if counts.ndim == 1 and len(counts):
        np.cumsum(counts, out=offsets[1:])
    if counts.ndim != 1 or offsets[-1] != total or (len(counts) and counts.min() < 0):
        raise FormatError(f"{where}: {name} should be non-negative counts summing to {total}")
    return offsets


@dataclasses.dataclass(frozen=True)
class MapPoints:
    """A sample's vector map reduced to what a polyline view reads: every feature's points as
    map.ktb stores them (1 cm increments and jumps, module docstring), with each feature's
    point count, kind and type. What a reader gives for vectors="points" (Sample.map_points),
    in place of the RoadGraph and signals; `points_cm()` sums the increments.

    Attributes:
      point_step_cm: int16 or int32 (3, P) x, y, z increments, 0 at a feature's first point.
      point_jump_cm: int32 or int64 (3, M0) at the first point of each feature that has points.
      point_count: int32 (M,) points of each feature, map order.
      kind: int8 (M,) MapFeatureKind.
      type: int8 (M,) the feature's LaneType / RoadLineType / RoadEdgeType code (0 for the others).
    """

    point_step_cm: np.ndarray
    point_jump_cm: np.ndarray
    point_count: np.ndarray
    kind: np.ndarray
    type: np.ndarray

    @classmethod
    def from_roadgraph(cls, roadgraph: RoadGraph) -> MapPoints:
        counts = roadgraph.points.lengths.astype(np.int32)
        step, jump = point_increments(quantize_points(roadgraph.points.values), counts)
        return cls(step, jump, counts, roadgraph.kind, roadgraph.type)

    def points_cm(self) -> np.ndarray:
        """int64 (3, P) x, y, z rows in POINT_UNITs, scene frame."""
        q, _ = _points(vars(self), "map_points", np.int64)
        assert q is not None
        return q

    def validate(self, where: str) -> None:
        m = len(self.point_count)
        p, m0 = int(self.point_count.sum()), int((self.point_count > 0).sum())
        for name, dtypes, shape in (
            ("point_step_cm", (np.int16, np.int32), (3, p)),
            ("point_jump_cm", (np.int32, np.int64), (3, m0)),
            ("point_count", (np.int32,), (m,)),
            ("kind", (np.int8,), (m,)),
            ("type", (np.int8,), (m,)),
        ):
            value = getattr(self, name)
            if not isinstance(value, np.ndarray) or value.dtype not in dtypes or value.shape != shape:
                want = " or ".join(np.dtype(d).name for d in dtypes)
                got = f"{getattr(value, 'dtype', type(value).__name__)} {getattr(value, 'shape', '')}"
                raise FormatError(f"{where}: map_points.{name} should be {want} {shape}, got {got}")
        if m and self.point_count.min() < 0:
            raise FormatError(f"{where}: map_points.point_count should be non-negative")


# The arrays of map.ktb that map_points_from_stored reads.
MAP_POINT_ARRAYS = ("kind", "type", "point_count", "point_step_cm", "point_jump_cm")


def map_points_from_stored(stored: dict, where: str) -> MapPoints:
    """The MapPoints of map.ktb's arrays (only MAP_POINT_ARRAYS are read).

    Raises:
      FormatError: one of them missing, or of the wrong dtype or shape, naming `where`.
    """
    missing = [name for name in MAP_POINT_ARRAYS if name not in stored]
    if missing:
        raise FormatError(f"{where}: lacks {missing}")
    for name in ("kind", "type", "point_count"):
        if stored[name].dtype.str != _STORED_DTYPES[name] or stored[name].shape != stored["kind"].shape:
            raise FormatError(
                f"{where}: {name} should be {np.dtype(_STORED_DTYPES[name])} like kind, got "
                f"{stored[name].dtype} {stored[name].shape}"
            )
    _points(stored, where, None)  # checks the increments and jumps against the counts
    return MapPoints(
        stored["point_step_cm"], stored["point_jump_cm"], stored["point_count"], stored["kind"], stored["type"]
    )


def _points(stored: dict, where: str, dtype) -> tuple[np.ndarray | None, np.ndarray]:
    """(x, y, z rows (3, P) in POINT_UNITs of `dtype`, the features' point offsets (M + 1,)):
    the running sum of the increments with the jumps put in (None for dtype None: checks only)."""
    step, jump = stored["point_step_cm"], stored["point_jump_cm"]
    if step.dtype.str not in ("<i2", "<i4") or step.ndim != 2 or step.shape[0] != 3:
        raise FormatError(f"{where}: point_step_cm should be int16 or int32 (3, n), got {step.dtype} {step.shape}")
    counts = stored["point_count"]
    point_offsets = _offsets(counts, step.shape[1], where, "point_count")
    firsts = point_offsets[:-1][counts > 0]
    if jump.dtype.str not in ("<i4", "<i8") or jump.shape != (3, len(firsts)):
        raise FormatError(
            f"{where}: point_jump_cm should be int32 or int64 (3, {len(firsts)}), got {jump.dtype} {jump.shape}"
        )
    if dtype is None:
        return None, point_offsets
    q = step.astype(dtype)
    q[:, firsts] = jump
    np.cumsum(q, axis=1, out=q)
    return q, point_offsets


def map_from_stored(stored: dict, where: str) -> tuple[RoadGraph, TrafficSignals]:
    """The scene-frame RoadGraph and TrafficSignals of map.ktb's arrays (the inverse of stored_map).

    Raises:
      FormatError: an array missing, unexpected, or of the wrong dtype or shape, naming `where`.
    """
    if set(stored) != set(STORED_MAP_ARRAYS):
        raise FormatError(f"{where}: holds {sorted(stored)}, expected {sorted(STORED_MAP_ARRAYS)}")
    for name, dtype in _STORED_DTYPES.items():
        if stored[name].dtype.str != dtype:
            raise FormatError(f"{where}: {name} should be {np.dtype(dtype)}, got {stored[name].dtype}")
    m = len(stored["id"])
    for name in (
        "kind",
        "type",
        "point_count",
        "speed_limit_mph",
        "interpolating",
        *(f"{n}_count" for n in ROADGRAPH_LINKS),
    ):
        if stored[name].shape != (m,):
            raise FormatError(f"{where}: {name} should be ({m},) like id, got {stored[name].shape}")
    q, point_offsets = _points(stored, where, np.int64)
    assert q is not None
    for name, item in ROADGRAPH_LINKS.items():
        values = stored[name]
        if values.shape[1:] != item or values.ndim != 1 + len(item):
            raise FormatError(
                f"{where}: {name} should be (n, {', '.join(map(str, item))}), got {values.shape}"
                if item
                else f"{where}: {name} should be (n,), got {values.shape}"
            )
    # The ragged attributes' offsets in one running sum (one per attribute costs 10x more).
    counts_of = np.stack([stored[f"{name}_count"] for name in ROADGRAPH_LINKS])
    ragged_offsets = np.zeros((len(ROADGRAPH_LINKS), m + 1), np.int64)
    np.cumsum(counts_of, axis=1, out=ragged_offsets[:, 1:])
    totals = [len(stored[name]) for name in ROADGRAPH_LINKS]
    if m and (counts_of.min() < 0 or (ragged_offsets[:, -1] != totals).any()):
        for name, total in zip(ROADGRAPH_LINKS, totals):
            _offsets(stored[f"{name}_count"], total, where, f"{name}_count")  # names the one at fault
    elif not m and any(totals):
        name = next(n for n, total in zip(ROADGRAPH_LINKS, totals) if total)
        raise FormatError(f"{where}: {name}_count should be non-negative counts summing to {len(stored[name])}")
    ragged = {name: Ragged(offsets, stored[name]) for name, offsets in zip(ROADGRAPH_LINKS, ragged_offsets)}
    roadgraph = RoadGraph(
        id=stored["id"],
        kind=stored["kind"],
        type=stored["type"],
        # (P, 3) as the transpose of a C-ordered (3, P): the running sum and the
        # scaling run along rows (a C-ordered copy would cost as much again).
        points=Ragged(point_offsets, np.divide(q, POINT_SCALE).T),
        speed_limit_mph=stored["speed_limit_mph"],
        interpolating=stored["interpolating"],
        **ragged,
    )
    lane, state, stop = stored["signal_lane"], stored["signal_state"], stored["signal_stop_cm"]
    if lane.ndim != 1 or state.shape != lane.shape or stop.shape != (len(lane), 3):
        raise FormatError(
            f"{where}: signal_lane {lane.shape}, signal_state {state.shape} and signal_stop_cm "
            f"{stop.shape} should be (n,), (n,) and (n, 3)"
        )
    signals = TrafficSignals(
        lane=Ragged(_offsets(stored["signal_count"], len(lane), where, "signal_count"), lane),
        state=state,
        stop_point=dequantize_points(stop.astype(np.int64)),
    )
    return roadgraph, signals
