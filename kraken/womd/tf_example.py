"""WOMD tf.Example bytes to a `Scene`, straight from the wire format (no TensorFlow).

WOMD ships every split twice: Scenario protos and fixed-size `tf.train.Example` records (the
`tf_example/` folders) that Waymo converts from them (waymo_open_dataset/data_conversion/
scenario_conversion.cc). Wire layout (tensorflow/core/example/{example,feature}.proto):

    Example  { Features features = 1; }
    Features { map<string, Feature> feature = 1; }     entry: { string key = 1; Feature value = 2; }
    Feature  { oneof { BytesList bytes_list = 1; FloatList float_list = 2; Int64List int64_list = 3; } }
    *List    { repeated bytes|float|int64 value = 1; }  floats and int64s packed (unpacked read too)

`parse_example` gives every feature as a flat numpy array (what `tf.io.parse_single_example`
gives, before reshaping); `scene_from_tf_example_bytes` builds the scene model from them.
Lengths come from the record, never from constants: the number of agent slots from `state/id`,
the past / future steps from `state/past/x` / `state/future/x`, the roadgraph samples (20,000 in
early releases, 30,000 later) from `roadgraph_samples/xyz`, the signal slots from
`traffic_light_state/current/state`.

What the format lacks, and how the scene shows it:
- Agents: at most the record's slots (128); the modeled agents (tracks_to_predict) first,
  sorted by id, then context agents by distance to the SDC; slots with id -1 are padding and
  are dropped. Positions are float32 (widened to float64). Invalid states hold -1.
- Map: no polylines with topology, only sampled points (1 m apart, cubic-spline resampled;
  polygons sampled along their sides and closed) with id, type and direction. Consecutive
  valid samples of one (id, type) become one map feature; `kind` follows from the type code.
  No speed limits (0), no entry/exit lanes, neighbours or boundaries (empty rows).
- Signals: up to the record's slots per step (16); past and current always, future when the
  record has it.
- Timestamps: the signals' `timestamp_micros` (float32 seconds x 1e6, truncated; set for
  every step the Scenario had a signal row), else the agents' where some agent is valid,
  the rest spaced 0.1 s from the nearest known step.
- A record without any valid future state (the testing split) gives the current step as the
  last step, as a testing Scenario has.
"""

from __future__ import annotations

from typing import NoReturn

import numpy as np

from kraken.errors import RecordError
from kraken.scene import MapFeatureKind, ObjectType, Ragged, RoadGraph, Scene, Tracks, TrafficSignals
from kraken.scene.timeline import STEP_SECONDS
from kraken.womd import wire
from kraken.womd.decode import check_scene
from kraken.womd.wire import FIXED32, LEN, VARINT, WireError

__all__ = [
    "parse_example",
    "scene_from_tf_example_bytes",
    "is_tf_example",
    "peek_example_scenario_id",
    "INVALID",
    "ROADGRAPH_TYPE_OFFSET",
    "ROADGRAPH_KIND_TYPES",
    "STATE_FIELDS",
    "ABSENT_CHANNELS",
    "ABSENT_MAP_FIELDS",
]

INVALID = -1  # kInvalidFieldValue in scenario_conversion.h

# Raster channels (kraken.raster.CHANNEL_NAMES) a tf.Example cannot fill.
ABSENT_CHANNELS = ("lane_speed_limit",)
# RoadGraph attributes a tf.Example does not hold (its roadgraph samples carry points, type and
# feature id only): zeros and empty rows in the scene.
ABSENT_MAP_FIELDS = (
    "entry_lanes",
    "exit_lanes",
    "interpolating",
    "left_boundaries",
    "left_neighbors",
    "right_boundaries",
    "right_neighbors",
    "speed_limit_mph",
    "stop_sign_lanes",
)

# roadgraph_samples/type codes (scenario_conversion.cc GetMapFeatureType): the kind a code
# range belongs to and the offset that gives the Scenario sub-type back.
ROADGRAPH_KIND_TYPES = {
    MapFeatureKind.LANE: (0, 3),
    MapFeatureKind.ROAD_LINE: (5, 13),
    MapFeatureKind.ROAD_EDGE: (14, 16),
    MapFeatureKind.STOP_SIGN: (17, 17),
    MapFeatureKind.CROSSWALK: (18, 18),
    MapFeatureKind.SPEED_BUMP: (19, 19),
    MapFeatureKind.DRIVEWAY: (20, 20),
}
ROADGRAPH_TYPE_OFFSET = {MapFeatureKind.LANE: 0, MapFeatureKind.ROAD_LINE: 5, MapFeatureKind.ROAD_EDGE: 14}
_KIND_OF_TYPE = np.zeros(21, np.int8)
for _kind, (_lo, _hi) in ROADGRAPH_KIND_TYPES.items():
    _KIND_OF_TYPE[_lo : _hi + 1] = int(_kind)

# Per-state features: (feature suffix, Tracks field).
STATE_FIELDS = (
    ("x", "x"),
    ("y", "y"),
    ("z", "z"),
    ("length", "length"),
    ("width", "width"),
    ("height", "height"),
    ("bbox_yaw", "heading"),
    ("velocity_x", "vx"),
    ("velocity_y", "vy"),
)
_WINDOWS = ("past", "current", "future")

_BYTES, _FLOAT, _INT64 = 1, 2, 3
# Decoded only when the signals' timestamps leave a step unknown (most of them are -1).
_LATER = frozenset(f"state/{w}/timestamp_micros" for w in _WINDOWS)
_FLOAT_TAG = (1 << 3) | FIXED32
_INT64_TAG = (1 << 3) | VARINT


def _fail(kind: str, reason: str, field: str | None = None) -> NoReturn:
    raise RecordError(kind, reason, field=field)


def _entries(data: bytes) -> dict:
    """key -> (list kind, start, end) of each feature's value list; a later entry of a key wins."""
    out = {}
    for number, wire_type, a, b in wire.fields(data, 0, len(data)):
        if number != 1:
            continue
        if wire_type != LEN:
            raise WireError(f"Example.features has wire type {wire_type}", a)
        for n2, w2, ea, eb in wire.fields(data, a, b):
            if n2 != 1:
                continue
            if w2 != LEN:
                raise WireError(f"Features.feature has wire type {w2}", ea)
            raw_key, value = None, None
            for n3, w3, va, vb in wire.fields(data, ea, eb):
                if n3 == 1 and w3 == LEN:
                    raw_key = data[va:vb]
                elif n3 == 2 and w3 == LEN:
                    value = (va, vb)
            if raw_key is None:
                raise WireError("feature map entry without a key", ea)
            try:
                key = raw_key.decode("utf-8")
            except UnicodeDecodeError:
                raise WireError("feature key is not UTF-8", ea) from None
            kind, span = 0, (0, 0)
            if value is not None:
                for n4, w4, la, lb in wire.fields(data, *value):
                    if n4 in (_BYTES, _FLOAT, _INT64):
                        if w4 != LEN:
                            raise WireError(f"feature {key!r} list has wire type {w4}", la)
                        kind, span = n4, (la, lb)  # oneof: the last member set wins
            out[key] = (kind, *span)
    return out


def _float_values(data: bytes, key: str, a: int, b: int) -> np.ndarray:
    # The common layout: one packed run of little-endian floats, returned as a read-only view.
    if b > a and data[a] == (1 << 3) | LEN:
        length, start = wire.read_varint(data, a + 1, b)
        if start + length == b and length % 4 == 0:
            return np.frombuffer(data, "<f4", length // 4, start)
    parts = []
    for number, wire_type, va, vb in wire.fields(data, a, b):
        if number != 1:
            continue
        if wire_type == LEN:
            if (vb - va) % 4:
                raise WireError(f"feature {key!r}: packed floats are not a multiple of 4 bytes", va)
            parts.append(np.frombuffer(data, "<f4", (vb - va) // 4, va))
        elif wire_type == FIXED32:
            parts.append(np.frombuffer(data, "<f4", 1, va))
        else:
            raise WireError(f"feature {key!r}: float value has wire type {wire_type}", va)
    return np.concatenate(parts).astype(np.float32) if parts else np.zeros(0, np.float32)  # "<f4" -> native


def _int64_spans(data: bytes, key: str, a: int, b: int) -> list:
    """Spans of packed varint runs (an unpacked value is a run of one)."""
    if b > a and data[a] == (1 << 3) | LEN:
        length, start = wire.read_varint(data, a + 1, b)
        if start + length == b:
            return [(start, b)]
    spans = []
    for number, wire_type, va, vb in wire.fields(data, a, b):
        if number != 1:
            continue
        if wire_type not in (LEN, VARINT):
            raise WireError(f"feature {key!r}: int64 value has wire type {wire_type}", va)
        spans.append((va, vb))
    return spans


class _MinusOneTail:
    """An int64 feature that ends in `count` values of -1 (padding), kept unexpanded until needed."""

    def __init__(self, head: np.ndarray, count: int):
        self.head, self.count = head, count

    def __len__(self) -> int:
        return len(self.head) + self.count

    def expand(self) -> np.ndarray:
        return np.concatenate([self.head, np.full(self.count, -1, np.int64)])


def parse_example(data: bytes) -> dict:
    """Every feature of a serialized tf.train.Example as a flat array, in the record's order.

    Returns:
      key -> float32 array (FloatList; often a read-only view of `data`), int64 array
      (Int64List) or list of bytes (BytesList); a feature with no list set is an empty float32
      array (as TensorFlow reads it).

    Raises:
      WireError: the bytes are not a well-formed Example.
    """
    return {k: v.expand() if isinstance(v, _MinusOneTail) else v for k, v in _parse(data).items()}


def _parse(data: bytes, later: frozenset = frozenset()) -> dict:
    """parse_example, with int64 features that end in padding as _MinusOneTail, and those
    named in `later` left undecoded (_Later) until asked for."""
    data = bytes(data)
    entries = _entries(data)
    arr = np.frombuffer(data, np.uint8)
    out: dict[str, np.ndarray | list[bytes] | _Later] = {}
    ints = {}
    for key, (kind, a, b) in entries.items():
        if kind == _FLOAT:
            out[key] = _float_values(data, key, a, b)
        elif kind == _INT64:
            spans = _int64_spans(data, key, a, b)
            if key in later:
                out[key] = _Later(data, arr, key, spans)
            else:
                ints[key] = spans
        elif kind == _BYTES:
            out[key] = [data[va:vb] for n, w, va, vb in wire.fields(data, a, b) if n == 1 and w == LEN]
        else:
            out[key] = np.zeros(0, np.float32)
    out.update(_decode_ints(data, arr, ints))
    return out


class _Later:
    """An int64 feature not decoded yet."""

    def __init__(self, data: bytes, arr: np.ndarray, key: str, spans: list):
        self.data, self.arr, self.key, self.spans = data, arr, key, spans

    def expand(self) -> np.ndarray:
        value = _decode_ints(self.data, self.arr, {self.key: self.spans})[self.key]
        return value.expand() if isinstance(value, _MinusOneTail) else value


def _decode_ints(data: bytes, arr: np.ndarray, ints: dict) -> dict:
    """key -> int64 values (or _MinusOneTail) of int64 features given by their varint spans."""
    int_keys = [(key, len(spans)) for key, spans in ints.items()]
    int_spans = [span for spans in ints.values() for span in spans]
    out = {}
    if int_spans:
        # Padding (-1, ten bytes each) ends most fixed-size features: count it by comparing
        # bytes, and decode only what comes before it.
        tails = [_minus_one_tail(data, a, b) for a, b in int_spans]
        heads = [(a, b - 10 * t) for (a, b), t in zip(int_spans, tails)]
        # Flags, types and valid masks are runs of one-byte varints: each byte is a value.
        one_byte = [b > a and arr[a:b].max() < 0x80 for a, b in heads]
        rest = [span for span, single in zip(heads, one_byte) if not single]
        values, counts = wire.decode_varint_stream(
            arr, np.array([a for a, _ in rest], np.int64), np.array([b for _, b in rest], np.int64)
        )
        bounds = np.zeros(len(counts) + 1, np.int64)
        np.cumsum(counts, out=bounds[1:])
        decoded = []
        r = 0
        for (a, b), single in zip(heads, one_byte):
            if single:
                decoded.append(arr[a:b].astype(np.int64))
            else:
                decoded.append(values[bounds[r] : bounds[r + 1]])
                r += 1
        i = 0
        for key, n in int_keys:
            if n == 1:
                out[key] = _MinusOneTail(decoded[i], tails[i]) if tails[i] else decoded[i]
            else:
                parts = []
                for j in range(i, i + n):
                    parts.append(decoded[j])
                    parts.append(np.full(tails[j], -1, np.int64))
                out[key] = np.concatenate(parts)
            i += n
    return out


_MINUS_ONE = b"\xff" * 9 + b"\x01"
_minus_ones = [memoryview(_MINUS_ONE * 4096)]  # grown on demand; a slice of it copies nothing


def _minus_one_run(count: int) -> memoryview:
    while len(_minus_ones[0]) < 10 * count:
        _minus_ones[0] = memoryview(bytes(_minus_ones[0]) * 2)
    return _minus_ones[0][: 10 * count]


def _minus_one_tail(data: bytes, a: int, b: int) -> int:
    """How many -1 varints end data[a:b] (binary search over byte comparisons)."""
    most = (b - a) // 10
    if most < 8 or not data.endswith(_MINUS_ONE, a, b):
        return 0
    lo, hi = 1, most  # lo: a count known to match
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if data.endswith(_minus_one_run(mid), a, b):
            lo = mid
        else:
            hi = mid - 1
    # The byte before the run must end a varint, or the run's first 0xff bytes belong to it.
    while lo and b - 10 * lo > a and data[b - 10 * lo - 1] >= 0x80:
        lo -= 1
    return lo


def is_tf_example(data: bytes, size: int | None = None) -> bool:
    """Whether a record is a tf.train.Example rather than a Scenario, from its first bytes.

    An Example's first field is `features` (1, length-delimited) and spans the whole record (a
    serializer writes it once). A Scenario's field 1 is timestamps_seconds: fixed64, or a
    packed run followed by the other fields, never the whole record.

    Args:
      data: the record, or its first (at least 11) bytes when `size` is given.
      size: the record's length, when `data` is only its head.
    """
    size = len(data) if size is None else size
    if len(data) < 2 or data[0] != (1 << 3) | LEN:
        return False
    try:
        length, start = wire.read_varint(data, 1, min(len(data), 11))
    except WireError:
        return False
    return start + length == size


def peek_example_scenario_id(data: bytes) -> str | None:
    """`scenario/id` of a tf.Example record, or None when it cannot be read (for error reports)."""
    try:
        entries = _entries(bytes(data))
        kind, a, b = entries.get("scenario/id", (0, 0, 0))
        if kind != _BYTES:
            return None
        for number, wire_type, va, vb in wire.fields(data, a, b):
            if number == 1 and wire_type == LEN:
                return bytes(data[va:vb]).decode("utf-8")
    except (WireError, UnicodeDecodeError, IndexError):
        return None
    return None


class _Features:
    """The parsed features with shape checks that name the feature."""

    def __init__(self, values: dict):
        self.values = values

    def get(self, key: str, dtype, required: bool = True):
        value = self.values.get(key)
        if isinstance(value, (_MinusOneTail, _Later)):
            value = self.values[key] = value.expand()
        if value is None:
            if required:
                _fail("missing_field", f"the record has no feature {key!r}", key)
            return None
        want = np.dtype(dtype)
        if not isinstance(value, np.ndarray) or (value.dtype != want and len(value)):
            got = "bytes" if isinstance(value, list) else value.dtype
            _fail("wrong_shape", f"feature {key!r} should be a {want} list, got {got}", key)
        return value.astype(want, copy=False)

    def selected(self, key: str, keep: np.ndarray) -> np.ndarray:
        """values[keep] of an int64 feature with one value per `keep` entry, without expanding
        its padding when `keep` selects none of it."""
        value = self.values.get(key)
        if isinstance(value, _MinusOneTail) and len(value) == len(keep) and not keep[len(value.head) :].any():
            return value.head[keep[: len(value.head)]]
        return self.rows(key, np.int64, len(keep), width=1)[:, 0][keep]

    def rows(self, key: str, dtype, rows: int, required: bool = True, width: int | None = None):
        """The feature as (rows, width); width is inferred unless given."""
        value = self.get(key, dtype, required)
        if value is None:
            return None
        if width is None:
            if rows == 0 or len(value) % rows:
                _fail("wrong_shape", f"feature {key!r} has {len(value)} values, not a multiple of {rows} rows", key)
            width = len(value) // rows
        if len(value) != rows * width:
            _fail(
                "wrong_shape",
                f"feature {key!r} should have {rows} x {width} = {rows * width} values, got {len(value)}",
                key,
            )
        return value.reshape(rows, width)


def _check_finite(key: str, values: np.ndarray, valid: np.ndarray) -> None:
    if np.isfinite(values.sum()):  # one pass in the usual case: NaN or inf would propagate
        return
    bad = valid & ~np.isfinite(values)
    if bad.any():
        index = tuple(int(v[0]) for v in np.nonzero(bad))
        _fail("non_finite", f"valid entry holds {values[index]}", f"{key}[{', '.join(map(str, index))}]")


def _tracks(f: _Features):
    ids = f.get("state/id", np.float32)
    slots = len(ids)
    if slots == 0:
        _fail("empty", "the record has no agent slots", "state/id")
    windows = {}
    for window in _WINDOWS:
        valid = f.rows(f"state/{window}/valid", np.int64, slots, required=window != "future")
        windows[window] = valid
    steps = {w: (0 if v is None else v.shape[1]) for w, v in windows.items()}
    if steps["current"] != 1:
        _fail(
            "wrong_shape",
            f"state/current/valid should have 1 step per agent, got {steps['current']}",
            "state/current/valid",
        )
    keep = ids != INVALID
    present = [w for w in _WINDOWS if steps[w]]
    joined = {"valid": np.concatenate([windows[w][keep] for w in present], axis=1) == 1}
    for suffix, _ in STATE_FIELDS:
        values = np.concatenate(
            [f.rows(f"state/{w}/{suffix}", np.float32, slots, width=steps[w])[keep] for w in present], axis=1
        )
        if not np.isfinite(values.sum()):  # find the feature and slot to name
            for w in present:
                key = f"state/{w}/{suffix}"
                _check_finite(key, f.rows(key, np.float32, slots, width=steps[w]), (windows[w] == 1) & keep[:, None])
        joined[suffix] = values
    _check_finite("state/id", ids, keep)
    if not np.all(ids[keep] == np.round(ids[keep])) or np.abs(ids[keep]).max(initial=0) > 2**24:
        _fail("out_of_range", "state/id holds a value that is not a whole number below 2**24", "state/id")
    types = f.get("state/type", np.float32)
    if len(types) != slots:
        _fail(
            "wrong_shape", f"state/type should have {slots} values (one per state/id), got {len(types)}", "state/type"
        )
    types = types[keep]
    if not np.all(np.isin(types, list(ObjectType))):
        _fail("out_of_range", "state/type holds a value that is not an ObjectType code (0-4)", "state/type")
    tracks = Tracks(
        id=ids[keep].astype(np.int32),
        object_type=types.astype(np.int8),
        valid=joined["valid"],
        **{
            field: joined[suffix].astype(np.float64 if field in Tracks.FLOAT64_FIELDS else np.float32)
            for suffix, field in STATE_FIELDS
        },
    )
    return tracks, keep, steps


def _agent_micros(f: _Features, keep: np.ndarray, steps: dict) -> np.ndarray:
    """state/*/timestamp_micros of the kept agents, (agents, steps); -1 where unknown."""
    parts = []
    for window in _WINDOWS:
        if steps[window]:
            stamps = f.rows(
                f"state/{window}/timestamp_micros", np.int64, len(keep), required=False, width=steps[window]
            )
            parts.append(np.full((len(keep), steps[window]), INVALID, np.int64) if stamps is None else stamps)
    return np.concatenate(parts, axis=1)[keep]


def _agent_flags(f: _Features, keep: np.ndarray, name: str, required: bool) -> np.ndarray | None:
    value = f.get(name, np.int64, required)
    if value is None:
        return None
    if len(value) != len(keep):
        _fail("wrong_shape", f"{name} should have {len(keep)} values (one per state/id), got {len(value)}", name)
    return value[keep]


def _roadgraph(f: _Features) -> RoadGraph:
    xyz = f.get("roadgraph_samples/xyz", np.float32)
    if len(xyz) % 3:
        _fail("wrong_shape", f"roadgraph_samples/xyz has {len(xyz)} values, not 3 per sample", "roadgraph_samples/xyz")
    samples = len(xyz) // 3
    xyz = xyz.reshape(samples, 3)
    valid = f.rows("roadgraph_samples/valid", np.int64, samples, width=1)[:, 0] == 1
    ids = f.selected("roadgraph_samples/id", valid)
    types = f.selected("roadgraph_samples/type", valid)
    _check_finite("roadgraph_samples/xyz", xyz, valid[:, None])
    points = xyz[valid].astype(np.float64)
    bad = np.flatnonzero((types < 0) | (types > 20) | (types == 4))
    if len(bad):
        _fail(
            "out_of_range",
            f"valid sample has type {types[bad[0]]}, not a roadgraph type code",
            f"roadgraph_samples/type[{int(np.flatnonzero(valid)[bad[0]])}]",
        )
    # A feature is a run of samples sharing (id, type): the converter writes them feature by feature.
    start = np.ones(len(ids), bool)
    start[1:] = (ids[1:] != ids[:-1]) | (types[1:] != types[:-1])
    first = np.flatnonzero(start)
    offsets = np.append(first, len(ids)).astype(np.int64)
    n = len(first)
    kind = _KIND_OF_TYPE[types[first]]
    sub_type = types[first].copy()
    for k, offset in ROADGRAPH_TYPE_OFFSET.items():
        sub_type[kind == int(k)] -= offset
    sub_type[~np.isin(kind, list(map(int, ROADGRAPH_TYPE_OFFSET)))] = 0
    empty = Ragged(np.zeros(n + 1, np.int64), np.zeros(0, np.int64))
    return RoadGraph(
        id=ids[first].astype(np.int64),
        kind=kind.astype(np.int8),
        type=sub_type.astype(np.int8),
        points=Ragged(offsets, points),
        speed_limit_mph=np.zeros(n, np.float64),
        interpolating=np.zeros(n, bool),
        entry_lanes=empty,
        exit_lanes=empty,
        stop_sign_lanes=empty,
        left_neighbors=Ragged(np.zeros(n + 1, np.int64), np.zeros((0, 5), np.int64)),
        right_neighbors=Ragged(np.zeros(n + 1, np.int64), np.zeros((0, 5), np.int64)),
        left_boundaries=Ragged(np.zeros(n + 1, np.int64), np.zeros((0, 4), np.int64)),
        right_boundaries=Ragged(np.zeros(n + 1, np.int64), np.zeros((0, 4), np.int64)),
    )


def _signals(f: _Features, steps: dict) -> tuple[TrafficSignals, np.ndarray]:
    """The signal states per step, and each step's timestamp_micros (-1 where unknown)."""
    current = f.get("traffic_light_state/current/state", np.int64)
    slots = len(current)
    lanes, states, points, counts, stamps = [], [], [], [], []
    for window in _WINDOWS:
        rows = steps[window]
        prefix = f"traffic_light_state/{window}/"
        required = window != "future"
        valid = f.rows(prefix + "valid", np.int64, rows, required=required, width=slots) if rows else None
        if valid is None:
            counts.extend([0] * rows)
            stamps.append(np.full(rows, INVALID, np.int64))
            continue
        valid = valid == 1
        state = f.rows(prefix + "state", np.int64, rows, width=slots)
        lane = f.rows(prefix + "id", np.int64, rows, required=False, width=slots)
        if lane is None:
            lane = np.full((rows, slots), INVALID, np.int64)
        xyz = np.stack([f.rows(prefix + c, np.float32, rows, width=slots) for c in "xyz"], axis=-1)
        for c, name in enumerate("xyz"):
            _check_finite(prefix + name, xyz[..., c], valid)
        bad = valid & ((state < 0) | (state > 8))
        if bad.any():
            t, s = (int(v[0]) for v in np.nonzero(bad))
            _fail(
                "out_of_range",
                f"valid slot holds state {state[t, s]}, not a SignalState code",
                f"{prefix}state[{t}, {s}]",
            )
        lanes.append(lane[valid])
        states.append(state[valid])
        points.append(xyz[valid])
        counts.extend(valid.sum(axis=1).tolist())
        micros = f.rows(prefix + "timestamp_micros", np.int64, rows, required=False, width=1)
        stamps.append(np.full(rows, INVALID, np.int64) if micros is None else micros[:, 0])
    offsets = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    signals = TrafficSignals(
        lane=Ragged(offsets, np.concatenate(lanes).astype(np.int64)),
        state=np.concatenate(states).astype(np.int8),
        stop_point=np.concatenate(points).astype(np.float64).reshape(-1, 3),
    )
    return signals, np.concatenate(stamps)


def _timestamps(agent_micros, signal_micros: np.ndarray, current: int) -> np.ndarray:
    """Seconds per step from the signals' timestamp_micros, else the agents' (`agent_micros()`
    is called only when some step's signal time is unknown), else 0.1 s from a known step."""
    known = signal_micros
    if (known < 0).any():
        known = np.maximum(agent_micros().max(axis=0, initial=INVALID), signal_micros)
    seconds = known / 1e6
    have = np.flatnonzero(known >= 0)
    steps = np.arange(len(known))
    if len(have) == 0:
        return (steps - current) * STEP_SECONDS + current * STEP_SECONDS
    # The nearest known step (the earlier one on a tie), from its two neighbours among the
    # sorted known steps: a steps x known matrix would take gigabytes for a record whose windows
    # claim thousands of steps.
    after = np.minimum(np.searchsorted(have, steps), len(have) - 1)
    before = np.maximum(after - 1, 0)
    nearest = np.where(np.abs(steps - have[before]) <= np.abs(have[after] - steps), have[before], have[after])
    return np.where(known >= 0, seconds, seconds[nearest] + STEP_SECONDS * (steps - nearest))


def _scene(values: dict) -> Scene:
    f = _Features(values)
    scenario_id = values.get("scenario/id")
    if not isinstance(scenario_id, list) or len(scenario_id) != 1:
        _fail("missing_field", "the record has no scenario/id (one bytes value)", "scenario/id")
    try:
        scenario_id = scenario_id[0].decode("utf-8")
    except UnicodeDecodeError:
        _fail("not_a_scenario", "scenario/id is not UTF-8", "scenario/id")
    tracks, keep, steps = _tracks(f)
    current = steps["past"]
    is_sdc = _agent_flags(f, keep, "state/is_sdc", True)
    sdc = np.flatnonzero(is_sdc == 1)
    if len(sdc) != 1:
        _fail("missing_field", f"state/is_sdc should mark exactly one agent, marks {len(sdc)}", "state/is_sdc")
    predict = _agent_flags(f, keep, "state/tracks_to_predict", True)
    rows = np.flatnonzero(predict == 1).astype(np.int32)
    difficulty = _agent_flags(f, keep, "state/difficulty_level", False)
    difficulty = np.zeros(len(rows), np.int8) if difficulty is None else difficulty[rows].clip(0, 2).astype(np.int8)
    interest = _agent_flags(f, keep, "state/objects_of_interest", False)
    interest_ids = np.zeros(0, np.int32) if interest is None else tracks.id[interest == 1]
    roadgraph = _roadgraph(f)
    signals, signal_micros = _signals(f, steps)
    timestamps = _timestamps(lambda: _agent_micros(f, keep, steps), signal_micros, current)
    num_steps = len(timestamps)
    if steps["future"] and not tracks.valid[:, current + 1 :].any():
        # No observed future (the testing split): end at the current step, as its Scenario does.
        num_steps = current + 1
        tracks = Tracks(
            **{
                name: getattr(tracks, name)[:, :num_steps] if getattr(tracks, name).ndim == 2 else getattr(tracks, name)
                for name in Tracks.__dataclass_fields__
            }
        )
        end = signals.lane.offsets[num_steps]
        signals = TrafficSignals(
            Ragged(signals.lane.offsets[: num_steps + 1], signals.lane.values[:end]),
            signals.state[:end],
            signals.stop_point[:end],
        )
        timestamps = timestamps[:num_steps]
    return Scene(
        scenario_id=scenario_id,
        timestamps=timestamps.astype(np.float64),
        current_time_index=int(current),
        sdc_track_index=int(sdc[0]),
        tracks=tracks,
        roadgraph=roadgraph,
        signals=signals,
        tracks_to_predict=rows,
        difficulty=difficulty,
        objects_of_interest=interest_ids.astype(np.int32),
    )


def scene_from_tf_example_bytes(data: bytes, *, path: str | None = None, record: int | None = None) -> Scene:
    """Decodes one serialized WOMD `tf.train.Example` into a validated `Scene`.

    Args:
      data: the record's bytes.
      path, record: where the bytes came from, named in errors.

    Returns:
      The scene; it has passed `Scene.validate()` and `check_scene()`.

    Raises:
      RecordError: naming the feature: a missing key ("missing_field"), a feature of the wrong
        length or list type ("wrong_shape"), NaN or inf in a valid entry ("non_finite"), bytes
        that are not an Example ("not_a_scenario").
    """
    scenario_id = None
    try:
        values = _parse(data, _LATER)
        sid = values.get("scenario/id")
        if isinstance(sid, list) and len(sid) == 1:
            scenario_id = sid[0].decode("utf-8", "replace")
        scene = _scene(values)
        scene.validate()
        check_scene(scene)
    except WireError as err:
        raise RecordError(
            "not_a_scenario", f"not a valid tf.Example proto: {err}", path=path, record=record, scenario_id=scenario_id
        ) from None
    except RecordError as err:
        raise RecordError(
            err.kind, err.reason, path=path, record=record, field=err.field, scenario_id=scenario_id
        ) from None
    except ValueError as err:
        raise RecordError("not_a_scenario", str(err), path=path, record=record, scenario_id=scenario_id) from None
    return scene
