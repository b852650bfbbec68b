"""Scenario proto bytes to a `Scene`, straight from the wire format (see kraken.womd.wire).

Field numbers follow waymo_open_dataset/protos/scenario.proto and map.proto (proto2). The
result equals what the official `scenario_pb2.Scenario` parser reports, field for field; the
tests check that on the real fixture and on synthetic scenes, in every byte layout.

Only the top-level Scenario is walked in Python. Every other message type is decoded in bulk,
all its messages at once, by kraken.womd.wire.scan_messages / decode_columns: any field order,
omitted fields (defaults), unknown fields and known ones with another wire type (skipped, as
the official parser does), a singular field given twice (the last wins; for a singular
message field the last occurrence wins instead of being merged), repeated scalars packed, not
packed, or both. Bytes that are not a valid message (overruns, bad varints, groups, field 0)
go to the pure-Python reader, which names the fault; `stats` counts those messages.
"""

from __future__ import annotations

import re
import struct

import numpy as np

from kraken.errors import RecordError
from kraken.scene import MapFeatureKind, Ragged, RoadGraph, Scene, Tracks, TrafficSignals
from kraken.womd import wire
from kraken.womd.wire import FIXED64, LEN, VARINT, WireError

__all__ = ["scene_from_scenario_bytes", "check_scene", "peek_scenario_id", "MAX_ABS_COORDINATE"]

# Larger coordinates are not a place on Earth's surface in any metric frame; they would also
# lose all sub-metre precision once a featurizer works in float32.
MAX_ABS_COORDINATE = 1.0e7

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
    "x": "center_x", "y": "center_y", "z": "center_z", "vx": "velocity_x", "vy": "velocity_y",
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

def _wire_type_error(what: str, got: int, want: int) -> WireError:
    return WireError(f"{what} has wire type {got}, expected {want}", -1)


def _varint_value(buf: bytes, a: int, b: int, bits: int = 64) -> int:
    """Value of the varint in buf[a:b] as a signed integer of `bits` (int32 or int64 fields)."""
    value, _ = wire.read_varint(buf, a, b)
    value &= (1 << bits) - 1
    return value - (1 << bits) if value >> (bits - 1) else value


def _decode_message_py(buf: bytes, a: int, b: int, schema) -> dict:
    """Decodes one message in pure Python, in any field order (the slow, general path)."""
    by_number = {number: (name, kind) for name, number, kind in schema}
    out = {}
    for number, wire_type, va, vb in wire.fields(buf, a, b):
        if number not in by_number:
            continue
        name, kind = by_number[number]
        want = wire.KINDS[kind][0]
        if wire_type != want:
            raise _wire_type_error(f"field {number} ({name})", wire_type, want)
        if kind == "double":
            out[name] = struct.unpack_from("<d", buf, va)[0]
        elif kind == "float":
            out[name] = struct.unpack_from("<f", buf, va)[0]
        elif kind == "message":
            out[name] = (va, vb)
        else:
            out[name] = _varint_value(buf, va, vb, 32 if kind == "int32" else 64)
    return out


def _fill_slow(buf: bytes, columns: dict, rows: np.ndarray, starts, ends, schema) -> None:
    """Re-decodes the messages at `rows` with the general path, in place."""
    for row in rows:
        values = _decode_message_py(buf, int(starts[row]), int(ends[row]), schema)
        for name, _, kind in schema:
            default = (-1, -1) if kind == "message" else 0
            columns[name][row] = values.get(name, default)


class _Slow:
    """Counts the messages that took the pure-Python path (malformed input, in practice)."""

    def __init__(self):
        self.messages = 0

    def fields(self, buf: bytes, spans, rows) -> None:
        """Walks the messages at `rows` in Python: raises the WireError that locates the fault."""
        for row in rows:
            self.messages += 1
            a, b = spans[row]
            list(wire.fields(buf, int(a), int(b)))
        if len(rows):
            raise WireError("field encoding the vectorised reader does not accept", int(spans[rows[0]][0]))


def _decode_many(buf, arr, starts, ends, schema, slow: _Slow) -> dict:
    starts = np.asarray(starts, np.int64)
    ends = np.asarray(ends, np.int64)
    columns, ok = wire.decode_columns(arr, starts, ends, schema)
    if not ok.all():
        bad = np.flatnonzero(~ok)
        slow.messages += len(bad)
        _fill_slow(buf, columns, bad, starts, ends, schema)  # raises the located WireError
    return columns


def _tags(*pairs) -> tuple[int, ...]:
    return tuple((number << 3) | wire_type for number, wire_type in pairs)


def _span_arrays(spans: list) -> tuple[np.ndarray, np.ndarray]:
    if not spans:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pairs = np.array(spans, np.int64)
    return pairs[:, 0].copy(), pairs[:, 1].copy()


def _scan(buf, arr, starts, ends, slow: _Slow, **kwargs) -> wire.Scan:
    scan = wire.scan_messages(arr, starts, ends, **kwargs)
    if not scan.ok.all():
        slow.fields(buf, np.stack([starts, ends], axis=-1), np.flatnonzero(~scan.ok))
    return scan


_RUN_TAGS = {(2 << 3) | LEN: "tracks", (7 << 3) | LEN: "dynamic_map_states", (8 << 3) | LEN: "map_features"}
_TIMESTAMP_RUN = re.compile(b"(?:\x09.{8})+", re.DOTALL)


def _scenario_fields(buf: bytes) -> dict:
    """Walks the top-level Scenario message."""
    top = {
        "timestamps": [], "tracks": [], "objects_of_interest": [], "dynamic_map_states": [],
        "map_features": [], "tracks_to_predict": [], "scenario_id": None, "sdc_track_index": None,
        "current_time_index": None,
    }
    end = len(buf)
    pos = 0
    while pos < end:
        # Hundreds of tracks, signal steps and map features follow one another: take a run of
        # them with a tight loop before going back to the general field reader.
        tag = buf[pos]
        name = _RUN_TAGS.get(tag)
        if name is not None:
            spans = top[name]
            run_start = pos
            while pos + 3 < end and buf[pos] == tag:
                length = buf[pos + 1]
                start = pos + 2
                if length >= 0x80:  # messages of 128 B to 2 MB: two or three length bytes
                    second = buf[pos + 2]
                    if second < 0x80:
                        length = (length & 0x7F) | (second << 7)
                        start = pos + 3
                    else:
                        length, start = wire.read_varint(buf, pos + 1, end)
                if start + length > end:
                    break  # the general reader below reports it
                spans.append((start, start + length))
                pos = start + length
            if pos != run_start:
                continue
        if tag == 0x09:  # a run of unpacked timestamps_seconds: 0x09 + 8 bytes each
            match = _TIMESTAMP_RUN.match(buf, pos)
            if match:
                count = (match.end() - pos) // 9
                top["timestamps"].extend(struct.unpack_from("<" + "xd" * count, buf, pos))
                pos = match.end()
                continue
        number, wire_type, a, b, pos = wire.next_field(buf, pos, end)
        if number == 1:  # timestamps_seconds, repeated double: unpacked in proto2, packed allowed
            if wire_type == FIXED64:
                top["timestamps"].append(struct.unpack_from("<d", buf, a)[0])
            elif wire_type == LEN and (b - a) % 8 == 0:
                top["timestamps"].extend(struct.unpack_from(f"<{(b - a) // 8}d", buf, a))
            else:
                raise _wire_type_error("timestamps_seconds", wire_type, FIXED64)
        elif number in (2, 7, 8, 11):
            if wire_type != LEN:
                raise _wire_type_error(f"field {number}", wire_type, LEN)
            name = {2: "tracks", 7: "dynamic_map_states", 8: "map_features", 11: "tracks_to_predict"}[number]
            top[name].append((a, b))
        elif number == 4:  # objects_of_interest, repeated int32
            if wire_type == VARINT:
                top["objects_of_interest"].append(_varint_value(buf, a, b, 32))
            elif wire_type == LEN:
                pos = a
                while pos < b:
                    value, nxt = wire.read_varint(buf, pos, b)
                    top["objects_of_interest"].append(_varint_value(buf, pos, nxt, 32))
                    pos = nxt
            else:
                raise _wire_type_error("objects_of_interest", wire_type, VARINT)
        elif number == 5:
            if wire_type != LEN:
                raise _wire_type_error("scenario_id", wire_type, LEN)
            try:
                top["scenario_id"] = buf[a:b].decode("utf-8")
            except UnicodeDecodeError:
                raise WireError("scenario_id is not UTF-8", a) from None
        elif number in (6, 10):
            if wire_type != VARINT:
                raise _wire_type_error(f"field {number}", wire_type, VARINT)
            top["sdc_track_index" if number == 6 else "current_time_index"] = _varint_value(buf, a, b, 32)
        # Fields 12 and 13 (lidar, camera tokens) and unknown fields are not part of the model.
    return top


_STATE_TAG = (3 << 3) | LEN
_TRACK_HEADS = (((1 << 3) | VARINT, "int32"), ((2 << 3) | VARINT, "enum"))


def _is_heads_then_run(arr: np.ndarray, start: int, end: int, heads, run_tag: int) -> bool:
    allowed = [tag for tag, _ in heads]
    buf = memoryview(arr)
    pos = start
    try:
        while pos < end:
            tag = buf[pos]
            if tag == run_tag:
                allowed = []
            elif tag in allowed:
                allowed = allowed[allowed.index(tag) + 1:]
            else:
                return False
            _, _, _, _, pos = wire.next_field(buf, pos, end)
    except WireError:
        return False
    return True


def _heads_then_run(arr: np.ndarray, starts: np.ndarray, ends: np.ndarray, heads, run_tag: int):
    """The layout serializers write for a track, a road line or a signal step: optional varint
    fields `heads` ((tag, kind), in order), then only items of `run_tag`. Returns (columns, (owner,
    item pos)) when every message is so, else None (the caller scans them)."""
    if not len(starts) or not _is_heads_then_run(arr, int(starts[0]), int(ends[0]), heads, run_tag):
        return None  # the first message says the others are likely in another layout too
    cursor = starts.copy()
    columns = []
    for tag, kind in heads:
        present = np.flatnonzero((arr[cursor] == tag) & (cursor < ends))
        values, size = wire._varints_at(arr, cursor[present] + 1)
        if (size > 10).any():
            return None
        column = np.zeros(len(starts), wire.KINDS[kind][1])
        column[present] = values.view(np.int64).astype(column.dtype)
        columns.append(column)
        cursor[present] += 1 + size
    if (cursor > ends).any():
        return None
    items = wire.chain_items(arr, cursor, ends, run_tag)
    return None if items is None else (columns, items)


def _decode_tracks(buf: bytes, arr: np.ndarray, spans: list, num_steps: int, slow: _Slow) -> Tracks:
    n = len(spans)
    track_start, track_end = _span_arrays(spans)
    ascending = _heads_then_run(arr, track_start, track_end, _TRACK_HEADS, _STATE_TAG)
    if ascending is not None:
        (ids, types), (owner, pos) = ascending
    else:
        scan = _scan(buf, arr, track_start, track_end, slow, singular=_tags((1, VARINT), (2, VARINT)),
                     run_tag=_STATE_TAG)
        ids = wire.values_at(arr, scan.last[0], "int32")
        types = wire.values_at(arr, scan.last[1], "enum")
        owner, pos = scan.run
    counts = np.bincount(owner, minlength=n)
    bad = np.flatnonzero(counts != num_steps)
    if len(bad):
        i = int(bad[0])
        raise RecordError(
            "not_a_scenario",
            f"track has {counts[i]} states, expected {num_steps} (one per timestamp)",
            field=f"tracks[{i}].states",
        )
    starts, ends = wire.len_spans(arr, pos)
    cols = _decode_many(buf, arr, starts, ends, OBJECT_STATE, slow)
    shape = (n, num_steps)
    return Tracks(
        id=ids,
        object_type=types,
        **{name: cols[name].reshape(shape) for name, _, _ in OBJECT_STATE},
    )


# MapFeature's oneof members (field numbers = MapFeatureKind values), their LEN tags.
_KIND_NUMBERS = tuple(int(k) for k in MapFeatureKind)
_MEMBER_TAGS = _tags(*((k, LEN) for k in _KIND_NUMBERS))
# Lane fields: singular speed limit, type, interpolating; repeated entry/exit lanes (packed
# LEN or unpacked VARINT, both may appear), neighbours and boundaries; runs of polyline points.
_LANE_SINGULAR = _tags((1, FIXED64), (2, VARINT), (3, VARINT))
_LANE_LISTS = {name: _tags((number, VARINT), (number, LEN)) for number, name in LANE_LISTS.items()}
_LANE_MESSAGES = {name: (number << 3) | LEN for number, name in LANE_MESSAGES.items()}
_LANE_LISTED = tuple(t for tags in _LANE_LISTS.values() for t in tags) + tuple(_LANE_MESSAGES.values())
_STOP_SIGN_LANES = _tags((1, VARINT), (1, LEN))


class _RoadGraphBuilder:
    """Decodes map features in bulk: each member kind is scanned once, in any field order."""

    def __init__(self, buf: bytes, arr: np.ndarray, spans: list, slow: _Slow):
        self.buf, self.arr, self.slow = buf, arr, slow
        self.n = len(spans)
        self.starts, self.ends = _span_arrays(spans)

    def decode(self) -> RoadGraph:
        arr, n = self.arr, self.n
        scan = _scan(self.buf, arr, self.starts, self.ends, self.slow,
                     singular=_tags((1, VARINT)) + _MEMBER_TAGS)
        ids = wire.values_at(arr, scan.last[0], "int64")
        members = scan.last[1:]
        which = np.argmax(members, axis=0)  # a oneof: the member given last wins
        member_pos = members[which, np.arange(n)] if n else np.zeros(0, np.int64)
        if n and (member_pos < 0).any():
            row = int(np.flatnonzero(member_pos < 0)[0])
            raise RecordError(
                "missing_field", "map feature has none of lane, road_line, road_edge, stop_sign, "
                "crosswalk, speed_bump, driveway", field=f"map_features[{row}]"
            )
        kinds = np.array(_KIND_NUMBERS, np.int8)[which] if n else np.zeros(0, np.int8)
        ms, me = wire.len_spans(arr, member_pos)
        types = np.zeros(n, np.int8)
        speed = np.zeros(n, np.float64)
        interpolating = np.zeros(n, bool)
        point_rows, point_pos = [], []  # per kind group: feature row and MapPoint field start
        lists = {name: ([], []) for name in ("entry_lanes", "exit_lanes", "stop_sign_lanes")}
        messages = {name: ([], []) for name in LANE_MESSAGES.values()}

        lanes = np.flatnonzero(kinds == MapFeatureKind.LANE)
        if len(lanes):
            lane = self._scan(ms[lanes], me[lanes], singular=_LANE_SINGULAR, listed=_LANE_LISTED,
                              run_tag=(8 << 3) | LEN)
            speed[lanes] = wire.values_at(arr, lane.last[0], "double")
            types[lanes] = wire.values_at(arr, lane.last[1], "enum")
            interpolating[lanes] = wire.values_at(arr, lane.last[2], "bool")
            point_rows.append(lanes[lane.run[0]])
            point_pos.append(lane.run[1])
            for name, tags in _LANE_LISTS.items():
                self._add_list(lists[name], lanes, lane, tags)
            for name, tag in _LANE_MESSAGES.items():
                owner, pos = lane.listed[tag]
                messages[name][0].append(lanes[owner])
                messages[name][1].append(pos)
        lines = np.flatnonzero((kinds == MapFeatureKind.ROAD_LINE) | (kinds == MapFeatureKind.ROAD_EDGE))
        if len(lines):
            line = _heads_then_run(arr, ms[lines], me[lines], (((1 << 3) | VARINT, "enum"),), (2 << 3) | LEN)
            if line is None:
                scan = self._scan(ms[lines], me[lines], singular=_tags((1, VARINT)), run_tag=(2 << 3) | LEN)
                line = ([wire.values_at(arr, scan.last[0], "enum")], scan.run)
            types[lines] = line[0][0]
            point_rows.append(lines[line[1][0]])
            point_pos.append(line[1][1])
        polygons = np.flatnonzero(kinds >= MapFeatureKind.CROSSWALK)
        if len(polygons):
            polygon = _heads_then_run(arr, ms[polygons], me[polygons], (), (1 << 3) | LEN)
            owner, pos = polygon[1] if polygon else self._scan(ms[polygons], me[polygons], run_tag=(1 << 3) | LEN).run
            point_rows.append(polygons[owner])
            point_pos.append(pos)
        signs = np.flatnonzero(kinds == MapFeatureKind.STOP_SIGN)
        if len(signs):
            sign = self._scan(ms[signs], me[signs], singular=_tags((2, LEN)), listed=_STOP_SIGN_LANES)
            has = np.flatnonzero(sign.last[0] >= 0)  # one optional position
            point_rows.append(signs[has])
            point_pos.append(sign.last[0][has])
            self._add_list(lists["stop_sign_lanes"], signs, sign, _STOP_SIGN_LANES)

        rows = np.concatenate(point_rows) if point_rows else np.zeros(0, np.int64)
        pos = np.concatenate(point_pos) if point_pos else np.zeros(0, np.int64)
        order = np.argsort(rows, kind="stable")  # each group lists a feature's points in order
        rows, pos = rows[order], pos[order]
        offsets = _offsets(rows, np.ones(len(rows), np.int64), n)
        starts, ends = wire.len_spans(arr, pos)
        pc = _decode_many(self.buf, arr, starts, ends, MAP_POINT, self.slow)
        points = np.stack([pc["x"], pc["y"], pc["z"]], axis=-1).reshape(-1, 3)
        left_neighbors, right_neighbors = self._message_lists(messages, ("left_neighbors", "right_neighbors"), LANE_NEIGHBOR)
        left_boundaries, right_boundaries = self._message_lists(messages, ("left_boundaries", "right_boundaries"),
                                                                BOUNDARY_SEGMENT)
        return RoadGraph(
            id=ids,
            kind=kinds,
            type=types,
            points=Ragged(offsets, points),
            speed_limit_mph=speed,
            interpolating=interpolating,
            entry_lanes=self._int_list(lists["entry_lanes"]),
            exit_lanes=self._int_list(lists["exit_lanes"]),
            stop_sign_lanes=self._int_list(lists["stop_sign_lanes"]),
            left_neighbors=left_neighbors,
            right_neighbors=right_neighbors,
            left_boundaries=left_boundaries,
            right_boundaries=right_boundaries,
        )

    def _scan(self, starts, ends, **kwargs) -> wire.Scan:
        return _scan(self.buf, self.arr, starts, ends, self.slow, **kwargs)

    @staticmethod
    def _add_list(target, rows, scan, tags) -> None:
        """Adds the occurrences of a repeated int64 field (unpacked VARINT and packed LEN tags)."""
        for tag in tags:
            owner, pos = scan.listed[tag]
            target[0].append(rows[owner])
            target[1].append(pos)

    def _int_list(self, parts) -> Ragged:
        arr = self.arr
        rows = np.concatenate(parts[0]) if parts[0] else np.zeros(0, np.int64)
        pos = np.concatenate(parts[1]) if parts[1] else np.zeros(0, np.int64)
        order = np.lexsort((pos, rows))  # by feature, then where they occur
        rows, pos = rows[order], pos[order]
        packed = (arr[pos] & 7) == LEN
        starts, ends = wire.len_spans(arr, pos)
        _, nbytes = wire._varints_at(arr, pos + 1)
        starts = np.where(packed, starts, pos + 1)  # an unpacked element: its varint alone
        ends = np.where(packed, ends, pos + 1 + nbytes)
        values, counts = wire.decode_varint_stream(arr, starts, ends)
        return Ragged(_offsets(rows, counts, self.n), values)

    def _message_lists(self, messages, names: tuple[str, str], schema) -> tuple[Ragged, Ragged]:
        """Decodes the left and right lists of one message type in a single pass."""
        arr = self.arr
        rows, pos = [], []
        for name in names:
            r = np.concatenate(messages[name][0]) if messages[name][0] else np.zeros(0, np.int64)
            p = np.concatenate(messages[name][1]) if messages[name][1] else np.zeros(0, np.int64)
            order = np.lexsort((p, r))
            rows.append(r[order])
            pos.append(p[order])
        starts, ends = wire.len_spans(arr, np.concatenate(pos))
        cols = _decode_many(self.buf, arr, starts, ends, schema, self.slow)
        values = np.stack([cols[f].astype(np.int64) for f, _, _ in schema], axis=-1).reshape(-1, len(schema))
        split = len(rows[0])
        return tuple(
            Ragged(_offsets(r, np.ones(len(r), np.int64), self.n), part)
            for r, part in zip(rows, (values[:split], values[split:]))
        )


def _offsets(rows: np.ndarray, counts: np.ndarray, n: int) -> np.ndarray:
    """CSR offsets over n rows from the row of each span and the item count of each span."""
    per_row = np.bincount(rows, weights=counts, minlength=n).astype(np.int64) if len(rows) else np.zeros(n, np.int64)
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(per_row, out=offsets[1:])
    return offsets


def _decode_signals(buf: bytes, arr: np.ndarray, spans: list, slow: _Slow) -> TrafficSignals:
    n = len(spans)
    starts, ends = _span_arrays(spans)
    steps = _heads_then_run(arr, starts, ends, (), (1 << 3) | LEN)
    owner, pos = steps[1] if steps else _scan(buf, arr, starts, ends, slow, run_tag=(1 << 3) | LEN).run
    item_starts, item_ends = wire.len_spans(arr, pos)
    cols = _decode_many(buf, arr, item_starts, item_ends, LANE_STATE, slow)
    stop = cols["stop_point"]
    has_point = stop[:, 0] >= 0
    points = np.zeros((len(item_starts), 3), np.float64)
    if has_point.any():
        pc = _decode_many(buf, arr, stop[has_point, 0], stop[has_point, 1], MAP_POINT, slow)
        points[has_point] = np.stack([pc["x"], pc["y"], pc["z"]], axis=-1)
    offsets = _offsets(owner, np.ones(len(owner), np.int64), n)
    return TrafficSignals(lane=Ragged(offsets, cols["lane"]), state=cols["state"], stop_point=points)


def _decode_required(buf: bytes, arr: np.ndarray, spans: list, slow: _Slow) -> tuple[np.ndarray, np.ndarray]:
    schema = (("track_index", 1, "int32"), ("difficulty", 2, "enum"))
    starts, ends = _span_arrays(spans)
    cols = _decode_many(buf, arr, starts, ends, schema, slow)
    return cols["track_index"], cols["difficulty"]


def peek_scenario_id(data: bytes) -> str | None:
    """The scenario_id of a record, or None when it cannot be read (for error reports)."""
    try:
        for number, wire_type, a, b in wire.fields(data, 0, len(data)):
            if number == 5 and wire_type == LEN:
                return data[a:b].decode("utf-8")
    except (WireError, UnicodeDecodeError, IndexError):
        return None
    return None


def scene_from_scenario_bytes(data: bytes, *, path: str | None = None, record: int | None = None,
                              stats: dict | None = None) -> Scene:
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
        top = _scenario_fields(data)
        scenario_id = top["scenario_id"]
        if scenario_id is None or not top["timestamps"] or not top["tracks"]:
            missing = [name for name, key in (("scenario_id", "scenario_id"), ("timestamps_seconds", "timestamps"), ("tracks", "tracks")) if not top[key]]
            raise RecordError(
                "not_a_scenario",
                f"missing {', '.join(missing)}: these bytes are not a WOMD Scenario",
                field=missing[0],
            )
        arr = wire.as_padded_array(data)
        timestamps = np.array(top["timestamps"], np.float64)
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
            "not_a_scenario", f"not a valid Scenario proto: {err}", path=path, record=record,
            field=field, scenario_id=scenario_id,
        ) from None
    except RecordError as err:
        raise RecordError(
            err.kind, err.reason, path=path, record=record, field=err.field, scenario_id=scenario_id
        ) from None
    if top["current_time_index"] is None:
        raise RecordError("missing_field", "current_time_index is not set", path=path, record=record,
                          field="current_time_index", scenario_id=scenario_id)
    if top["sdc_track_index"] is None:
        raise RecordError("missing_field", "no SDC: sdc_track_index is not set", path=path,
                          record=record, field="sdc_track_index", scenario_id=scenario_id)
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
        objects_of_interest=np.array(top["objects_of_interest"], np.int32),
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
    """Checks what a usable scenario needs beyond shapes: indices in range, finite coordinates.

    Raises:
      RecordError: naming the first offending field.
    """

    def fail(kind, reason, field):
        raise RecordError(kind, reason, field=field, scenario_id=scene.scenario_id)

    tracks = scene.tracks
    n, steps = tracks.num_tracks, tracks.num_steps
    if not 0 <= scene.current_time_index < steps:
        fail("out_of_range", f"current_time_index should be in [0, {steps}), got {scene.current_time_index}",
             "current_time_index")
    if not 0 <= scene.sdc_track_index < n:
        kind = "missing_field" if scene.sdc_track_index < 0 else "out_of_range"
        fail(kind, f"no SDC: sdc_track_index should be in [0, {n}), got {scene.sdc_track_index}",
             "sdc_track_index")
    bad = np.flatnonzero((scene.tracks_to_predict < 0) | (scene.tracks_to_predict >= n))
    if len(bad):
        i = int(bad[0])
        fail("out_of_range", f"track_index should be in [0, {n}), got {scene.tracks_to_predict[i]}",
             f"tracks_to_predict[{i}].track_index")
    unknown = np.setdiff1d(scene.objects_of_interest, tracks.id)
    if len(unknown):
        fail("out_of_range", f"objects_of_interest names track id {unknown[0]}, which no track has",
             "objects_of_interest")
    if not np.all(np.isfinite(scene.timestamps)):
        fail("non_finite", "timestamps_seconds holds NaN or inf", "timestamps_seconds")
    for name, _, kind in OBJECT_STATE:
        if kind == "bool":
            continue
        values = getattr(tracks, name)
        limit = MAX_ABS_COORDINATE if name in ("x", "y", "z") else np.inf
        # One reduction per field; NaN propagates through max and fails the comparison.
        if np.abs(values).max(where=tracks.valid, initial=0.0) <= limit:
            continue
        bad = tracks.valid & ~(np.abs(values) <= limit)
        if bad.any():
            t, s = (int(v[0]) for v in np.nonzero(bad))
            value = values[t, s]
            kind_ = "non_finite" if not np.isfinite(value) else "out_of_range"
            fail(kind_, f"valid state holds {value} (coordinates must be finite and within "
                 f"{MAX_ABS_COORDINATE:g} m)", f"tracks[{t}].states[{s}].{OBJECT_STATE_PROTO_NAMES.get(name, name)}")
    points = scene.roadgraph.points
    if not np.abs(points.values).max(initial=0.0) <= MAX_ABS_COORDINATE:
        bad = ~(np.abs(points.values) <= MAX_ABS_COORDINATE)
        p, c = (int(v[0]) for v in np.nonzero(bad))
        feature = int(np.searchsorted(points.offsets, p, side="right") - 1)
        value = points.values[p, c]
        kind_ = "non_finite" if not np.isfinite(value) else "out_of_range"
        fail(kind_, f"map point holds {value} (coordinates must be finite and within {MAX_ABS_COORDINATE:g} m)",
             f"map_features[{feature}] point {p - points.offsets[feature]}.{'xyz'[c]}")
    bad = ~(np.abs(scene.signals.stop_point) <= MAX_ABS_COORDINATE)
    if bad.any():
        e, c = (int(v[0]) for v in np.nonzero(bad))
        step = int(np.searchsorted(scene.signals.lane.offsets, e, side="right") - 1)
        fail("non_finite" if not np.isfinite(scene.signals.stop_point[e, c]) else "out_of_range",
             f"stop point holds {scene.signals.stop_point[e, c]}",
             f"dynamic_map_states[{step}].lane_states[{e - scene.signals.lane.offsets[step]}].stop_point.{'xyz'[c]}")
