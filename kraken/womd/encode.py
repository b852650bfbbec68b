"""A `Scene` to Scenario proto bytes, written in bulk with numpy (the inverse of decode).

Fields are written in field-number order, as protobuf serializers do, and with the presence
WOMD's own files show: every field of a valid ObjectState, only center_z and valid of an invalid
one (plus any other non-zero value), every coordinate of a MapPoint. The official parser reads
the result back to the same values (tests check it with `scenario_pb2`).
"""

from __future__ import annotations

import struct

import numpy as np

from kraken.scene import MapFeatureKind, Scene
from kraken.womd import wire
from kraken.womd.decode import BOUNDARY_SEGMENT, LANE_NEIGHBOR, MAP_POINT, OBJECT_STATE, POINTS_FIELD, TYPE_FIELD

__all__ = ["LAYOUTS", "MESSAGE_CHILDREN", "scenario_bytes_from_scene", "relayout_scenario"]

_LEN = wire.LEN


def _split(data: np.ndarray, offsets: np.ndarray) -> list[bytes]:
    blob = data.tobytes()
    return [blob[a:b] for a, b in zip(offsets[:-1].tolist(), offsets[1:].tolist())]


def _track_entries(scene: Scene) -> list[bytes]:
    tracks = scene.tracks
    flat = {name: getattr(tracks, name).reshape(-1) for name, _, _ in OBJECT_STATE}
    valid = flat["valid"]
    present = {}
    for name, _, kind in OBJECT_STATE:
        if kind != "bool" and name != "z":
            present[name] = valid | (flat[name].view(np.uint64 if kind == "double" else np.uint32) != 0)
    data, offsets = wire.encode_columns(flat, OBJECT_STATE, present)
    data, offsets = wire.length_prefixed(data, offsets, (3 << 3) | _LEN)
    blob = data.tobytes()
    steps = tracks.num_steps
    out = []
    for i in range(tracks.num_tracks):
        head = wire.varint_field(1, tracks.id[i]) + wire.varint_field(2, tracks.object_type[i])
        states = blob[offsets[i * steps] : offsets[(i + 1) * steps]]
        out.append(wire.len_field(2, head + states))
    return out


def _point_entries(points: np.ndarray, tags: np.ndarray) -> list[bytes]:
    cols = {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]}
    data, offsets = wire.encode_columns(cols, MAP_POINT)
    return _split(*wire.length_prefixed(data, offsets, tags))


def _message_rows(values: np.ndarray, schema) -> list[bytes]:
    if len(values) == 0:
        return []
    cols = {name: values[:, i] for i, (name, _, _) in enumerate(schema)}
    return _split(*wire.encode_columns(cols, schema))


def _map_feature_entries(scene: Scene) -> list[bytes]:
    rg = scene.roadgraph
    point_feature = np.repeat(np.arange(rg.num_features), rg.points.lengths)
    point_tags = np.array([(POINTS_FIELD[MapFeatureKind(k)] << 3) | _LEN for k in rg.kind], np.uint8)
    points = _point_entries(rg.points.values, point_tags[point_feature]) if rg.num_points else []
    neighbors = {
        side: _message_rows(getattr(rg, f"{side}_neighbors").values, LANE_NEIGHBOR) for side in ("left", "right")
    }
    boundaries = {
        side: _message_rows(getattr(rg, f"{side}_boundaries").values, BOUNDARY_SEGMENT) for side in ("left", "right")
    }
    out = []
    for i in range(rg.num_features):
        kind = MapFeatureKind(int(rg.kind[i]))
        pts = b"".join(points[rg.points.offsets[i] : rg.points.offsets[i + 1]])
        if kind == MapFeatureKind.LANE:
            parts = [
                wire.tag(1, wire.FIXED64) + struct.pack("<d", rg.speed_limit_mph[i]),
                wire.varint_field(2, rg.type[i]),
            ]
            if rg.interpolating[i]:
                parts.append(wire.varint_field(3, 1))
            parts.append(pts)
            for number, ragged in ((9, rg.entry_lanes), (10, rg.exit_lanes)):
                row = ragged.row(i)
                if len(row):
                    parts.append(wire.len_field(number, wire.encode_packed_varints(row)))
            for number, rows, ragged in (
                (11, neighbors["left"], rg.left_neighbors),
                (12, neighbors["right"], rg.right_neighbors),
                (13, boundaries["left"], rg.left_boundaries),
                (14, boundaries["right"], rg.right_boundaries),
            ):
                parts.extend(wire.len_field(number, m) for m in rows[ragged.offsets[i] : ragged.offsets[i + 1]])
            member = b"".join(parts)
        elif kind in TYPE_FIELD:
            member = wire.varint_field(TYPE_FIELD[kind], rg.type[i]) + pts
        elif kind == MapFeatureKind.STOP_SIGN:
            member = b"".join(wire.varint_field(1, lane) for lane in rg.stop_sign_lanes.row(i)) + pts
        else:
            member = pts
        out.append(wire.len_field(8, wire.varint_field(1, rg.id[i]) + wire.len_field(int(kind), member)))
    return out


def _signal_entries(scene: Scene) -> list[bytes]:
    signals = scene.signals
    m = len(signals.state)
    points = _point_entries(signals.stop_point, np.full(m, (3 << 3) | _LEN, np.uint8)) if m else []
    head_cols = {"lane": signals.lane.values, "state": signals.state}
    head_schema = (("lane", 1, "int64"), ("state", 2, "enum"))
    heads = _split(*wire.encode_columns(head_cols, head_schema)) if m else []
    lane_states = [wire.len_field(1, h + p) for h, p in zip(heads, points)]
    offsets = signals.lane.offsets
    return [wire.len_field(7, b"".join(lane_states[offsets[s] : offsets[s + 1]])) for s in range(signals.num_steps)]


def scenario_bytes_from_scene(scene: Scene) -> bytes:
    """Serialises a scene as a `waymo.open_dataset.Scenario` proto.

    Raises:
      ValueError: the scene fails `Scene.validate()`.
    """
    scene.validate()
    parts = [wire.tag(1, wire.FIXED64) + struct.pack("<d", t) for t in scene.timestamps.tolist()]
    parts += _track_entries(scene)
    parts += [wire.varint_field(4, v) for v in scene.objects_of_interest]
    parts.append(wire.len_field(5, scene.scenario_id.encode("utf-8")))
    parts.append(wire.varint_field(6, scene.sdc_track_index))
    parts += _signal_entries(scene)
    parts += _map_feature_entries(scene)
    parts.append(wire.varint_field(10, scene.current_time_index))
    for index, difficulty in zip(scene.tracks_to_predict, scene.difficulty):
        parts.append(wire.len_field(11, wire.varint_field(1, index) + wire.varint_field(2, difficulty)))
    return b"".join(parts)


# Byte layouts ----------------------------------------------------------------------------------

LAYOUTS = ("ascending", "descending", "shuffled")

# Message types by name: field number -> child message type, and the packable repeated scalar
# fields (number -> wire type of one element). Field numbers from scenario.proto / map.proto.
MESSAGE_CHILDREN = {
    "Scenario": {2: "Track", 7: "DynamicMapState", 8: "MapFeature", 11: "RequiredPrediction"},
    "Track": {3: "ObjectState"},
    "DynamicMapState": {1: "TrafficSignalLaneState"},
    "TrafficSignalLaneState": {3: "MapPoint"},
    "MapFeature": {3: "Lane", 4: "Line", 5: "Line", 7: "StopSign", 8: "Polygon", 9: "Polygon", 10: "Polygon"},
    "Lane": {8: "MapPoint", 11: "LaneNeighbor", 12: "LaneNeighbor", 13: "BoundarySegment", 14: "BoundarySegment"},
    "LaneNeighbor": {6: "BoundarySegment"},
    "Line": {2: "MapPoint"},
    "StopSign": {2: "MapPoint"},
    "Polygon": {1: "MapPoint"},
}
_REPEATED_SCALARS = {
    "Scenario": {1: wire.FIXED64, 4: wire.VARINT},
    "Lane": {9: wire.VARINT, 10: wire.VARINT},
    "StopSign": {1: wire.VARINT},
}
# Repeated message fields (their items keep their order in every layout; other fields are singular).
_REPEATED_MESSAGES = {
    "Scenario": {2, 7, 8, 11},
    "Track": {3},
    "DynamicMapState": {1},
    "Lane": {8, 11, 12, 13, 14},
    "LaneNeighbor": {6},
    "Line": {2},
    "Polygon": {1},
}
# Shares of the shuffled layout's messages given a decoy or an unknown field: sprinkled, not in
# every message (docs/BENCHMARKS.md measures the cost when many leaf messages have them).
_DECOY_RATE = 0.01
_UNKNOWN_RATE = 0.01
# Field numbers no WOMD message defines, for the unknown fields of the shuffled layout: one-,
# two- and five-byte tags.
_UNKNOWN_NUMBERS = (15, 16, 300, 70000, (1 << 29) - 1)


def _field_bytes(number: int, wire_type: int, value: bytes) -> bytes:
    if wire_type == _LEN:
        return wire.tag(number, _LEN) + wire.encode_varint(len(value)) + value
    return wire.tag(number, wire_type) + value


def _unknown_field(rng: np.random.Generator) -> bytes:
    number = int(rng.choice(_UNKNOWN_NUMBERS))
    wire_type = int(rng.choice([wire.VARINT, wire.FIXED64, _LEN, wire.FIXED32]))
    if wire_type == wire.VARINT:
        value = wire.encode_varint(int(rng.integers(0, 1 << 40)))
    elif wire_type == wire.FIXED64:
        value = rng.bytes(8)
    elif wire_type == wire.FIXED32:
        value = rng.bytes(4)
    else:
        value = rng.bytes(int(rng.integers(0, 12)))
    return _field_bytes(number, wire_type, value)


def _decoy(wire_type: int, rng: np.random.Generator) -> bytes:
    """A value for an earlier occurrence of a singular scalar field (the last one wins)."""
    if wire_type == wire.VARINT:
        return wire.encode_varint(int(rng.integers(0, 2)))
    return rng.bytes(8 if wire_type == wire.FIXED64 else 4)


def _relayout_message(buf: bytes, a: int, b: int, kind: str, layout: str, rng) -> bytes:
    children = MESSAGE_CHILDREN.get(kind, {})
    scalars = _REPEATED_SCALARS.get(kind, {})
    repeated = _REPEATED_MESSAGES.get(kind, set())
    groups: dict[int, list[bytes]] = {}
    pos = a
    while pos < b:
        start = pos
        number, wire_type, va, vb, pos = wire.next_field(buf, pos, b)
        group = groups.setdefault(number, [])
        if number in children and wire_type == _LEN:
            group.append(_field_bytes(number, _LEN, _relayout_message(buf, va, vb, children[number], layout, rng)))
        elif number in scalars and layout == "shuffled":
            group.extend(_scalar_elements(buf, number, wire_type, va, vb, scalars[number]))
        else:
            group.append(buf[start:pos])
    numbers = sorted(groups, reverse=layout == "descending")
    if layout != "shuffled":
        return b"".join(b"".join(groups[n]) for n in numbers)
    for number in numbers:
        if number in scalars:
            groups[number] = _pack_some(number, groups[number], scalars[number], rng)
    singular = [
        n
        for n in numbers
        if n not in scalars
        and n not in repeated
        and len(groups[n]) == 1
        and groups[n][0][0] < 0x80
        and groups[n][0][0] & 7 in (wire.VARINT, wire.FIXED64, wire.FIXED32)
    ]
    if singular and rng.random() < _DECOY_RATE:  # one field of this message given twice
        number = singular[int(rng.integers(0, len(singular)))]
        wire_type = groups[number][0][0] & 7
        groups[number].insert(0, wire.tag(number, wire_type) + _decoy(wire_type, rng))
    if rng.random() < _UNKNOWN_RATE:
        groups.setdefault(-1, []).append(_unknown_field(rng))
    # A uniformly random interleaving of the groups: each field's occurrences keep their order.
    lists = [groups[n] for n in groups if groups[n]]
    order = rng.permutation(np.repeat(np.arange(len(lists)), [len(g) for g in lists]))
    taken = [0] * len(lists)
    out = []
    for g in order.tolist():
        out.append(lists[g][taken[g]])
        taken[g] += 1
    return b"".join(out)


def _scalar_elements(buf: bytes, number: int, wire_type: int, a: int, b: int, element_type: int) -> list[bytes]:
    """The elements of a repeated scalar field occurrence (packed or not), each as its own field."""
    if wire_type != _LEN:
        return [wire.tag(number, wire_type) + buf[a:b]]
    out = []
    pos = a
    while pos < b:
        if element_type == wire.FIXED64:
            nxt = pos + 8
        else:
            _, nxt = wire.read_varint(buf, pos, b)
        out.append(wire.tag(number, element_type) + buf[pos:nxt])
        pos = nxt
    return out


def _pack_some(number: int, elements: list[bytes], element_type: int, rng) -> list[bytes]:
    """Unpacked elements, or packed in one to three runs, some elements left unpacked between."""
    if len(elements) < 2 or rng.random() < 0.5:
        return elements
    tag = wire.tag(number, element_type)
    values = [e[len(tag) :] for e in elements]
    cuts = sorted(rng.choice(np.arange(1, len(values)), size=min(2, len(values) - 1), replace=False).tolist())
    out = []
    for lo, hi in zip([0] + cuts, cuts + [len(values)]):
        if hi - lo == 1 and rng.random() < 0.5:
            out.append(tag + values[lo])
        else:
            out.append(_field_bytes(number, _LEN, b"".join(values[lo:hi])))
    return out


def relayout_scenario(data: bytes, layout: str, seed: int = 0) -> bytes:
    """The same Scenario in another valid byte layout; the official parser reads the same values.

    Layouts:
      ascending   every message's fields in field-number order (what protobuf serializers write).
      descending  every message's fields in decreasing field-number order (a MapFeature's oneof
                  member before its id), plus an empty top-level field the proto does not define.
      shuffled    each message's fields in a seeded random interleaving (a repeated field's items
                  keep their order); repeated scalars unpacked, or packed in several runs mixed with
                  unpacked elements; an earlier decoy value before some singular scalars (the last
                  one wins) and unknown fields of every wire type and tag size, each in about 1 %
                  of the messages, one unknown field at the top level.

    Args:
      data: a serialized Scenario.
      layout: one of LAYOUTS.
      seed: the shuffled layout's seed (the same seed gives the same bytes).

    Raises:
      ValueError: an unknown layout, or bytes that are not a well-formed protobuf message.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout should be one of {', '.join(LAYOUTS)}, got {layout!r}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 13]))
    out = _relayout_message(data, 0, len(data), "Scenario", layout, rng)
    if layout == "descending":
        out = _field_bytes(14, _LEN, b"") + out
    elif layout == "shuffled":
        out = _unknown_field(rng) + out  # at least one the public proto does not define
    return out
