"""Scenario proto bytes to a `Scene`, straight from the wire format (see kraken.womd.wire).

Field numbers follow waymo_open_dataset/protos/scenario.proto and map.proto (proto2). The
result equals what the official `scenario_pb2.Scenario` parser reports, field for field; the
tests check that on the real fixture and on synthetic scenes, in every byte layout.

Every message type is decoded in bulk, all its messages at once, by the compiled walk of
kraken.womd.bulk (the top-level Scenario too): any field order, omitted fields (defaults),
unknown fields and known ones with another wire type (skipped, as the official parser does), a
singular field given twice (the last wins; for a singular message field the last occurrence
wins instead of being merged), repeated scalars packed, not packed, or both, a oneof member
before the id. Bytes that are not a valid message (overruns, bad varints, groups, field 0) go
to the pure-Python reader, which names the fault; `stats` counts those messages.
"""

from __future__ import annotations

import re

import numpy as np

from kraken.errors import RecordError
from kraken.scene import MapFeatureKind, ObjectType, Ragged, RoadGraph, Scene, Tracks, TrafficSignals
from kraken.womd import wire
from kraken.womd.wire import FIXED64, LEN, VARINT, WireError

__all__ = ["scene_from_scenario_bytes", "check_scene", "MAX_ABS_COORDINATE", "SCENARIO_ID_PATTERN"]

# Larger coordinates are not a place on Earth's surface in any metric frame; they would also
# lose all sub-metre precision once a featurizer works in float32.
MAX_ABS_COORDINATE = 1.0e7
# A scenario id names its sample's tar members (`<id>.<suffix>`: a USTAR name holds at most 100
# bytes, WebDataset splits it at the first dot, NUL ends it) and its entries in indices and
# dead letters. WOMD's ids are 16 hex digits; these characters and this length keep any id a
# plain name everywhere.
SCENARIO_ID_PATTERN = re.compile(r"[0-9A-Za-z_-]{1,64}")

OBJECT_STATE = (
    ("x", 2, "double"),
    ("y", 3, "double"),
    ("z", 4, "double"),
    ("length", 5, "float"),
    ("width", 6, "float"),
    ("height", 7, "float"),
    ("heading", 8, "float"),
    ("vx", 9, "float"),
    ("vy", 10, "float"),
    ("valid", 11, "bool"),
)
OBJECT_STATE_PROTO_NAMES = {
    "x": "center_x",
    "y": "center_y",
    "z": "center_z",
    "vx": "velocity_x",
    "vy": "velocity_y",
}
MAP_POINT = (("x", 1, "double"), ("y", 2, "double"), ("z", 3, "double"))
LANE_NEIGHBOR = (
    ("feature_id", 1, "int64"),
    ("self_start_index", 2, "int32"),
    ("self_end_index", 3, "int32"),
    ("neighbor_start_index", 4, "int32"),
    ("neighbor_end_index", 5, "int32"),
)
BOUNDARY_SEGMENT = (
    ("lane_start_index", 1, "int32"),
    ("lane_end_index", 2, "int32"),
    ("boundary_feature_id", 3, "int64"),
    ("boundary_type", 4, "enum"),
)
LANE_STATE = (("lane", 1, "int64"), ("state", 2, "enum"), ("stop_point", 3, "message"))

# Field number of the polyline / polygon / position member inside each MapFeature kind.
POINTS_FIELD = {
    MapFeatureKind.LANE: 8,
    MapFeatureKind.ROAD_LINE: 2,
    MapFeatureKind.ROAD_EDGE: 2,
    MapFeatureKind.STOP_SIGN: 2,
    MapFeatureKind.CROSSWALK: 1,
    MapFeatureKind.SPEED_BUMP: 1,
    MapFeatureKind.DRIVEWAY: 1,
}
# Field number of the type enum inside lane / road line / road edge.
TYPE_FIELD = {MapFeatureKind.LANE: 2, MapFeatureKind.ROAD_LINE: 1, MapFeatureKind.ROAD_EDGE: 1}
LANE_LISTS = {9: "entry_lanes", 10: "exit_lanes"}
LANE_MESSAGES = {11: "left_neighbors", 12: "right_neighbors", 13: "left_boundaries", 14: "right_boundaries"}


class _Slow:
    """The pure-Python path, for messages the compiled walk flags as malformed: it names the
    fault, and counts the messages it read."""

    def __init__(self):
        self.messages = 0

    def raise_fault(self, buf: bytes, starts, ends, rows) -> None:
        """Walks the messages at `rows` in Python: raises the WireError that locates the fault."""
        for row in rows:
            self.messages += 1
            list(wire.fields(buf, int(starts[row]), int(ends[row])))
        if len(rows):
            raise WireError("field encoding the compiled reader does not accept", int(starts[rows[0]]))


def _decode_many(buf, arr, starts, ends, schema, slow: _Slow) -> dict:
    from kraken.womd import bulk  # numba loads only when a Scenario is decoded (see _scan)

    columns, ok = bulk.decode_columns(arr, starts, ends, schema)
    if not ok.all():
        slow.raise_fault(buf, starts, ends, np.flatnonzero(~ok))
    return columns


def _tags(*pairs) -> tuple[int, ...]:
    return tuple((number << 3) | wire_type for number, wire_type in pairs)


def _scan(buf, arr, starts, ends, slow: _Slow, singular=(), listed=()):
    """kraken.womd.bulk.scan_messages; a malformed message raises the WireError that locates it."""
    # Imported here: encode.py and tf_example.py import this module for its schemas and checks,
    # and need no numba.
    from kraken.womd import bulk

    scan = bulk.scan_messages(arr, starts, ends, singular, listed)
    if not scan.ok.all():
        slow.raise_fault(buf, starts, ends, np.flatnonzero(~scan.ok))
    return scan


def _in_order(owner, where, value, *packed):
    """(owner, value) of a repeated scalar field's elements in field order, from its unpacked
    occurrences (owner, end position, value) and its packed runs (owner, end, values per run,
    concatenated values)."""
    if packed and len(packed[0]):
        p_owner, p_where, counts, p_values = packed
        owner = np.concatenate([owner, np.repeat(p_owner, counts)])
        where = np.concatenate([where, np.repeat(p_where, counts)])
        value = np.concatenate([value, p_values])
        order = np.lexsort((where, owner))  # stable: a run's elements keep their order
        owner, value = owner[order], value[order]
    return owner, value


def _repeated_varints(arr: np.ndarray, scan, number: int):
    """(owner, int64 value) of every element of repeated varint field `number`, packed (LEN)
    and unpacked (VARINT) occurrences both, in field order."""
    unpacked, packed = scan.listed[(number << 3) | VARINT], scan.listed[(number << 3) | LEN]
    values, counts = wire.decode_varint_stream(arr, packed.value, packed.stop) if len(packed) else (None, None)
    return _in_order(unpacked.owner, unpacked.stop, unpacked.value, packed.owner, packed.stop, counts, values)


def _timestamps(buf: bytes, top) -> np.ndarray:
    """timestamps_seconds, repeated double: unpacked in proto2 (what WOMD writes), packed allowed."""
    from kraken.womd.bulk import as_kind

    unpacked, packed = top.listed[(1 << 3) | FIXED64], top.listed[(1 << 3) | LEN]
    runs = []
    for a, b in zip(packed.value.tolist(), packed.stop.tolist()):
        if (b - a) % 8:
            raise WireError(f"packed timestamps_seconds of {b - a} bytes, not a multiple of 8", a)
        runs.append(np.frombuffer(buf, "<f8", (b - a) // 8, a))
    counts = np.array([len(r) for r in runs], np.int64)
    values = np.concatenate(runs) if runs else None
    _, out = _in_order(
        unpacked.owner, unpacked.stop, as_kind(unpacked.value, "double"), packed.owner, packed.stop, counts, values
    )
    return out.astype(np.float64)


_TOP_SINGULAR = _tags((5, LEN), (6, VARINT), (10, VARINT))  # scenario_id, sdc_track_index, current_time_index
_TOP_MESSAGES = {
    "tracks": (2 << 3) | LEN,
    "dynamic_map_states": (7 << 3) | LEN,
    "map_features": (8 << 3) | LEN,
    "tracks_to_predict": (11 << 3) | LEN,
}
# Fields 12 and 13 (lidar, camera tokens) and unknown fields are not part of the model.
_TOP_LISTED = _tags((1, FIXED64), (1, LEN), (4, VARINT), (4, LEN)) + tuple(_TOP_MESSAGES.values())


def _scenario_fields(buf: bytes, arr: np.ndarray, slow: _Slow) -> dict:
    """The top-level Scenario message: its scalars, and the spans of its repeated messages
    (kraken.womd.bulk.Items)."""
    top = _scan(buf, arr, [0], [len(buf)], slow, _TOP_SINGULAR, _TOP_LISTED)
    present = top.at[:, 0] >= 0
    scenario_id = None
    if present[0]:
        a, b = int(top.value[0, 0]), int(top.stop[0, 0])
        try:
            scenario_id = buf[a:b].decode("utf-8")
        except UnicodeDecodeError:
            raise WireError("scenario_id is not UTF-8", a) from None
    as_int32 = top.value[:, 0].astype(np.int32).tolist()
    fields = {
        "scenario_id": scenario_id,
        "sdc_track_index": as_int32[1] if present[1] else None,
        "current_time_index": as_int32[2] if present[2] else None,
        "timestamps": _timestamps(buf, top),
        "objects_of_interest": _repeated_varints(arr, top, 4)[1].astype(np.int32),
    }
    fields.update({name: top.listed[tag] for name, tag in _TOP_MESSAGES.items()})
    return fields


_TRACK_SINGULAR = _tags((1, VARINT), (2, VARINT))  # id, object_type
_TRACK_STATES = (3 << 3) | LEN


def _decode_tracks(buf: bytes, arr: np.ndarray, items, num_steps: int, slow: _Slow) -> Tracks:
    from kraken.womd.bulk import as_kind

    n = len(items)
    scan = _scan(buf, arr, items.value, items.stop, slow, _TRACK_SINGULAR, (_TRACK_STATES,))
    states = scan.listed[_TRACK_STATES]
    counts = np.bincount(states.owner, minlength=n)
    bad = np.flatnonzero(counts != num_steps)
    if len(bad):
        i = int(bad[0])
        raise RecordError(
            "not_a_scenario",
            f"track has {counts[i]} states, expected {num_steps} (one per timestamp)",
            field=f"tracks[{i}].states",
        )
    types = scan.value[1]
    bad = np.flatnonzero((types < 0) | (types > max(ObjectType)))
    if len(bad):
        i = int(bad[0])
        raise RecordError(
            "out_of_range",
            f"object_type should be one of {[int(t) for t in ObjectType]} (ObjectType), got {types[i]}",
            field=f"tracks[{i}].object_type",
        )
    cols = _decode_many(buf, arr, states.value, states.stop, OBJECT_STATE, slow)
    shape = (n, num_steps)
    return Tracks(
        id=as_kind(scan.value[0], "int32"),
        object_type=as_kind(types, "enum"),
        **{name: cols[name].reshape(shape) for name, _, _ in OBJECT_STATE},
    )


# MapFeature's oneof members (field numbers = MapFeatureKind values), their LEN tags.
_KIND_NUMBERS = tuple(int(k) for k in MapFeatureKind)
_MEMBER_TAGS = _tags(*((k, LEN) for k in _KIND_NUMBERS))
# Lane fields: singular speed limit, type, interpolating; repeated entry/exit lanes (packed
# LEN or unpacked VARINT, both may appear), neighbours and boundaries; polyline points.
_LANE_SINGULAR = _tags((1, FIXED64), (2, VARINT), (3, VARINT))
_LANE_MESSAGES = {name: (number << 3) | LEN for number, name in LANE_MESSAGES.items()}
_LANE_LISTED = (
    _tags(*((number, wt) for number in LANE_LISTS for wt in (VARINT, LEN)))
    + tuple(_LANE_MESSAGES.values())
    + _tags((POINTS_FIELD[MapFeatureKind.LANE], LEN))
)


class _RoadGraphBuilder:
    """Decodes map features in bulk: the features, then each member kind, then all their map
    points and lists at once."""

    def __init__(self, buf: bytes, arr: np.ndarray, items, slow: _Slow):
        self.buf, self.arr, self.slow = buf, arr, slow
        self.n = n = len(items)
        self.starts, self.ends = items.value, items.stop
        self.types = np.zeros(n, np.int8)
        self.speed = np.zeros(n, np.float64)
        self.interpolating = np.zeros(n, bool)
        # Per kind group: feature rows, and the payload spans of their MapPoints / list elements.
        self.points: list = []
        self.lists: dict[str, list] = {name: [] for name in ("entry_lanes", "exit_lanes", "stop_sign_lanes")}
        self.messages: dict[str, list] = {name: [] for name in LANE_MESSAGES.values()}

    def decode(self) -> RoadGraph:
        from kraken.womd.bulk import as_kind

        ids, kinds, ms, me = self._features()
        for rows, read in (
            (np.flatnonzero(kinds == MapFeatureKind.LANE), self._lanes),
            (np.flatnonzero((kinds == MapFeatureKind.ROAD_LINE) | (kinds == MapFeatureKind.ROAD_EDGE)), self._lines),
            (np.flatnonzero(kinds >= MapFeatureKind.CROSSWALK), self._polygons),
            (np.flatnonzero(kinds == MapFeatureKind.STOP_SIGN), self._stop_signs),
        ):
            if len(rows):
                read(rows, ms[rows], me[rows])
        rows, starts, ends = self._concat(self.points)
        order = np.argsort(rows, kind="stable")  # each group lists a feature's points in order
        pc = _decode_many(self.buf, self.arr, starts[order], ends[order], MAP_POINT, self.slow)
        points = np.stack([pc["x"], pc["y"], pc["z"]], axis=-1).reshape(-1, 3)
        offsets = _offsets(rows, np.ones(len(rows), np.int64), self.n)
        left_neighbors, right_neighbors = self._message_lists(("left_neighbors", "right_neighbors"), LANE_NEIGHBOR)
        left_boundaries, right_boundaries = self._message_lists(
            ("left_boundaries", "right_boundaries"), BOUNDARY_SEGMENT
        )
        return RoadGraph(
            id=as_kind(ids, "int64"),
            kind=kinds,
            type=self.types,
            points=Ragged(offsets, points),
            speed_limit_mph=self.speed,
            interpolating=self.interpolating,
            entry_lanes=self._int_list("entry_lanes"),
            exit_lanes=self._int_list("exit_lanes"),
            stop_sign_lanes=self._int_list("stop_sign_lanes"),
            left_neighbors=left_neighbors,
            right_neighbors=right_neighbors,
            left_boundaries=left_boundaries,
            right_boundaries=right_boundaries,
        )

    def _features(self):
        """(id, kind, member payload start, end) of every feature."""
        n = self.n
        scan = self._scan(self.starts, self.ends, _tags((1, VARINT)) + _MEMBER_TAGS)
        which = np.argmax(scan.at[1:], axis=0)  # a oneof: the member given last wins
        rows = 1 + which
        columns = np.arange(n)
        missing = np.flatnonzero(scan.at[rows, columns] < 0)
        if len(missing):
            raise RecordError(
                "missing_field",
                "map feature has none of lane, road_line, road_edge, stop_sign, crosswalk, speed_bump, driveway",
                field=f"map_features[{int(missing[0])}]",
            )
        kinds = np.array(_KIND_NUMBERS, np.int8)[which]
        return scan.value[0], kinds, scan.value[rows, columns], scan.stop[rows, columns]

    def _lanes(self, rows, starts, ends) -> None:
        from kraken.womd.bulk import as_kind

        lane = self._scan(starts, ends, _LANE_SINGULAR, _LANE_LISTED)
        self.speed[rows] = as_kind(lane.value[0], "double")
        self.types[rows] = as_kind(lane.value[1], "enum")
        self.interpolating[rows] = as_kind(lane.value[2], "bool")
        self._add_points(rows, lane.listed[_LANE_LISTED[-1]])
        for number, name in LANE_LISTS.items():
            owner, values = _repeated_varints(self.arr, lane, number)
            self.lists[name].append((rows[owner], values))
        for name, tag in _LANE_MESSAGES.items():
            items = lane.listed[tag]
            self.messages[name].append((rows[items.owner], items.value, items.stop))

    def _lines(self, rows, starts, ends) -> None:
        from kraken.womd.bulk import as_kind

        tag = (POINTS_FIELD[MapFeatureKind.ROAD_LINE] << 3) | LEN
        line = self._scan(starts, ends, _tags((TYPE_FIELD[MapFeatureKind.ROAD_LINE], VARINT)), (tag,))
        self.types[rows] = as_kind(line.value[0], "enum")
        self._add_points(rows, line.listed[tag])

    def _polygons(self, rows, starts, ends) -> None:
        tag = (POINTS_FIELD[MapFeatureKind.CROSSWALK] << 3) | LEN
        self._add_points(rows, self._scan(starts, ends, (), (tag,)).listed[tag])

    def _stop_signs(self, rows, starts, ends) -> None:
        lane_tags = _tags((1, VARINT), (1, LEN))
        sign = self._scan(starts, ends, _tags((POINTS_FIELD[MapFeatureKind.STOP_SIGN], LEN)), lane_tags)
        has = np.flatnonzero(sign.at[0] >= 0)  # one optional position
        self.points.append((rows[has], sign.value[0, has], sign.stop[0, has]))
        owner, values = _repeated_varints(self.arr, sign, 1)
        self.lists["stop_sign_lanes"].append((rows[owner], values))

    def _add_points(self, rows, items) -> None:
        self.points.append((rows[items.owner], items.value, items.stop))

    def _scan(self, starts, ends, singular=(), listed=()):
        return _scan(self.buf, self.arr, starts, ends, self.slow, singular, listed)

    @staticmethod
    def _concat(parts, width: int = 3):
        if not parts:
            return tuple(np.zeros(0, np.int64) for _ in range(width))
        return tuple(np.concatenate(column) for column in zip(*parts))

    def _int_list(self, name: str) -> Ragged:
        rows, values = self._concat(self.lists[name], 2)
        order = np.argsort(rows, kind="stable")  # by feature; each group is in field order
        return Ragged(_offsets(rows, np.ones(len(rows), np.int64), self.n), values[order])

    def _message_lists(self, names: tuple[str, str], schema) -> tuple[Ragged, Ragged]:
        """Decodes the left and right lists of one message type in a single pass."""
        rows, starts, ends = [], [], []
        for name in names:
            r, a, b = self._concat(self.messages[name])
            order = np.argsort(r, kind="stable")
            rows.append(r[order])
            starts.append(a[order])
            ends.append(b[order])
        cols = _decode_many(self.buf, self.arr, np.concatenate(starts), np.concatenate(ends), schema, self.slow)
        values = np.stack([cols[f].astype(np.int64) for f, _, _ in schema], axis=-1).reshape(-1, len(schema))
        split = len(rows[0])
        left, right = (
            Ragged(_offsets(r, np.ones(len(r), np.int64), self.n), part)
            for r, part in zip(rows, (values[:split], values[split:]))
        )
        return left, right


def _offsets(rows: np.ndarray, counts: np.ndarray, n: int) -> np.ndarray:
    """CSR offsets over n rows from the row of each span and the item count of each span."""
    per_row = np.bincount(rows, weights=counts, minlength=n).astype(np.int64) if len(rows) else np.zeros(n, np.int64)
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(per_row, out=offsets[1:])
    return offsets


def _decode_signals(buf: bytes, arr: np.ndarray, items, slow: _Slow) -> TrafficSignals:
    tag = (1 << 3) | LEN  # DynamicMapState.lane_states
    states = _scan(buf, arr, items.value, items.stop, slow, (), (tag,)).listed[tag]
    cols = _decode_many(buf, arr, states.value, states.stop, LANE_STATE, slow)
    stop = cols["stop_point"]
    has_point = stop[:, 0] >= 0
    points = np.zeros((len(states), 3), np.float64)
    if has_point.any():
        pc = _decode_many(buf, arr, stop[has_point, 0], stop[has_point, 1], MAP_POINT, slow)
        points[has_point] = np.stack([pc["x"], pc["y"], pc["z"]], axis=-1)
    offsets = _offsets(states.owner, np.ones(len(states), np.int64), len(items))
    return TrafficSignals(lane=Ragged(offsets, cols["lane"]), state=cols["state"], stop_point=points)


def _decode_required(buf: bytes, arr: np.ndarray, items, slow: _Slow) -> tuple[np.ndarray, np.ndarray]:
    schema = (("track_index", 1, "int32"), ("difficulty", 2, "enum"))
    cols = _decode_many(buf, arr, items.value, items.stop, schema, slow)
    return cols["track_index"], cols["difficulty"]


def scene_from_scenario_bytes(
    data: bytes, *, path: str | None = None, record: int | None = None, stats: dict | None = None
) -> Scene:
    """Decodes one serialized `waymo.open_dataset.Scenario` into a validated `Scene`.

    Every valid encoding decodes on the vectorised path: any field order, omitted, repeated or
    unknown fields, repeated scalars packed or not. Only malformed bytes take the pure-Python
    path (to name the fault), and `stats` shows when it ran.

    Args:
      data: the record's bytes.
      path, record: where the bytes came from, named in errors.
      stats: optional dict; "slow_messages" is set to the number of messages decoded by the
        pure-Python path (0 for any well-formed record), also when decoding fails.

    Returns:
      The scene; it has passed `Scene.validate()` and `check_scene()`.

    Raises:
      RecordError: the bytes are not a Scenario, or the Scenario is unusable (see check_scene).
    """
    data = bytes(data)
    slow = _Slow()
    try:
        return _scene_from_bytes(data, path, record, slow)
    finally:
        if stats is not None:
            stats["slow_messages"] = slow.messages


def _scene_from_bytes(data: bytes, path, record, slow: _Slow) -> Scene:
    scenario_id = None
    field = None
    try:
        arr = np.frombuffer(data, np.uint8)
        top = _scenario_fields(data, arr, slow)
        scenario_id = top["scenario_id"]
        if scenario_id is None or not len(top["timestamps"]) or not len(top["tracks"]):
            missing = [
                name
                for name, key in (
                    ("scenario_id", "scenario_id"),
                    ("timestamps_seconds", "timestamps"),
                    ("tracks", "tracks"),
                )
                if top[key] is None or not len(top[key])
            ]
            raise RecordError(
                "not_a_scenario",
                f"missing {', '.join(missing)}: these bytes are not a WOMD Scenario",
                field=missing[0],
            )
        timestamps = top["timestamps"]
        field = "tracks"
        tracks = _decode_tracks(data, arr, top["tracks"], len(timestamps), slow)
        field = "map_features"
        roadgraph = _RoadGraphBuilder(data, arr, top["map_features"], slow).decode()
        field = "dynamic_map_states"
        signals = _decode_signals(data, arr, top["dynamic_map_states"], slow)
        field = "tracks_to_predict"
        ttp, difficulty = _decode_required(data, arr, top["tracks_to_predict"], slow)
    except WireError as err:
        raise RecordError(
            "not_a_scenario",
            f"not a valid Scenario proto: {err}",
            path=path,
            record=record,
            field=field,
            scenario_id=scenario_id,
        ) from None
    except RecordError as err:
        raise RecordError(
            err.kind, err.reason, path=path, record=record, field=err.field, scenario_id=scenario_id
        ) from None
    if top["current_time_index"] is None:
        raise RecordError(
            "missing_field",
            "current_time_index is not set",
            path=path,
            record=record,
            field="current_time_index",
            scenario_id=scenario_id,
        )
    if top["sdc_track_index"] is None:
        raise RecordError(
            "missing_field",
            "no SDC: sdc_track_index is not set",
            path=path,
            record=record,
            field="sdc_track_index",
            scenario_id=scenario_id,
        )
    scene = Scene(
        scenario_id=scenario_id,
        timestamps=timestamps,
        current_time_index=int(top["current_time_index"]),
        sdc_track_index=int(top["sdc_track_index"]),
        tracks=tracks,
        roadgraph=roadgraph,
        signals=signals,
        tracks_to_predict=ttp,
        difficulty=difficulty,
        objects_of_interest=top["objects_of_interest"],
    )
    try:
        scene.validate()
        check_scene(scene)
    except RecordError as err:
        raise err.located(path=path, record=record) from None
    except ValueError as err:
        raise RecordError("not_a_scenario", str(err), path=path, record=record, scenario_id=scenario_id) from None
    return scene


def check_scene(scene: Scene) -> None:
    """Checks what a usable scenario needs beyond shapes: an id that can name files, indices in
    range, finite states and coordinates.

    Raises:
      RecordError: naming the first offending field.
    """

    def fail(kind, reason, field):
        raise RecordError(kind, reason, field=field, scenario_id=scene.scenario_id)

    if not SCENARIO_ID_PATTERN.fullmatch(scene.scenario_id):
        fail(
            "missing_field" if not scene.scenario_id else "out_of_range",
            f"scenario_id should be 1 to 64 of the characters 0-9 A-Z a-z _ - (it names the sample's files; "
            f"a WOMD id is 16 hex digits), got {scene.scenario_id[:80]!r}",
            "scenario_id",
        )
    tracks = scene.tracks
    n, steps = tracks.num_tracks, tracks.num_steps
    if not 0 <= scene.current_time_index < steps:
        fail(
            "out_of_range",
            f"current_time_index should be in [0, {steps}), got {scene.current_time_index}",
            "current_time_index",
        )
    if not 0 <= scene.sdc_track_index < n:
        kind = "missing_field" if scene.sdc_track_index < 0 else "out_of_range"
        fail(kind, f"no SDC: sdc_track_index should be in [0, {n}), got {scene.sdc_track_index}", "sdc_track_index")
    bad = np.flatnonzero((scene.tracks_to_predict < 0) | (scene.tracks_to_predict >= n))
    if len(bad):
        i = int(bad[0])
        fail(
            "out_of_range",
            f"track_index should be in [0, {n}), got {scene.tracks_to_predict[i]}",
            f"tracks_to_predict[{i}].track_index",
        )
    unknown = np.setdiff1d(scene.objects_of_interest, tracks.id)
    if len(unknown):
        fail(
            "out_of_range",
            f"objects_of_interest names track id {unknown[0]}, which no track has",
            "objects_of_interest",
        )
    if not np.all(np.isfinite(scene.timestamps)):
        fail("non_finite", "timestamps_seconds holds NaN or inf", "timestamps_seconds")
    for name, _, kind in OBJECT_STATE:
        if kind == "bool":
            continue
        values = getattr(tracks, name)
        # Sizes, heading and velocity are float32: any finite one is usable, inf is not (an
        # inf heading becomes NaN in the sample's future, an inf velocity in its current state).
        coordinate = name in ("x", "y", "z")
        limit = MAX_ABS_COORDINATE if coordinate else np.finfo(np.float32).max
        # One reduction per field; NaN propagates through max and fails the comparison.
        if np.abs(values).max(where=tracks.valid, initial=0.0) <= limit:
            continue
        bad = tracks.valid & ~(np.abs(values) <= limit)
        if bad.any():
            t, s = (int(v[0]) for v in np.nonzero(bad))
            value = values[t, s]
            kind_ = "non_finite" if not np.isfinite(value) else "out_of_range"
            need = f"coordinates must be finite and within {MAX_ABS_COORDINATE:g} m" if coordinate else "must be finite"
            fail(
                kind_,
                f"valid state holds {value} ({need})",
                f"tracks[{t}].states[{s}].{OBJECT_STATE_PROTO_NAMES.get(name, name)}",
            )
    points = scene.roadgraph.points
    if not np.abs(points.values).max(initial=0.0) <= MAX_ABS_COORDINATE:
        bad = ~(np.abs(points.values) <= MAX_ABS_COORDINATE)
        p, c = (int(v[0]) for v in np.nonzero(bad))
        feature = int(np.searchsorted(points.offsets, p, side="right") - 1)
        value = points.values[p, c]
        kind_ = "non_finite" if not np.isfinite(value) else "out_of_range"
        fail(
            kind_,
            f"map point holds {value} (coordinates must be finite and within {MAX_ABS_COORDINATE:g} m)",
            f"map_features[{feature}] point {p - points.offsets[feature]}.{'xyz'[c]}",
        )
    bad = ~(np.abs(scene.signals.stop_point) <= MAX_ABS_COORDINATE)
    if bad.any():
        e, c = (int(v[0]) for v in np.nonzero(bad))
        step = int(np.searchsorted(scene.signals.lane.offsets, e, side="right") - 1)
        fail(
            "non_finite" if not np.isfinite(scene.signals.stop_point[e, c]) else "out_of_range",
            f"stop point holds {scene.signals.stop_point[e, c]}",
            f"dynamic_map_states[{step}].lane_states[{e - scene.signals.lane.offsets[step]}].stop_point.{'xyz'[c]}",
        )
