"""Decoding Scenario bytes into the scene model: equality with the official parser, bad input."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from kraken.errors import RecordError
from kraken.scene import ROADGRAPH_LINKS, MapFeatureKind, ObjectType
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.encode import LAYOUTS, relayout_scenario, scenario_bytes_from_scene
from kraken.womd.tfrecord import read_records
from kraken.womd.wire import encode_varint
from tests.helpers import assert_scene_matches_proto, assert_scenes_equal, make_scene, replace


@pytest.fixture(scope="module")
def real_record(womd_fixture_path) -> bytes:
    return next(read_records(womd_fixture_path)).data


def test_real_fixture_has_the_documented_counts(real_record):
    scene = scene_from_scenario_bytes(real_record)
    assert scene.scenario_id == "637f20cafde22ff8"
    assert scene.num_steps == 91 and scene.current_time_index == 10 and scene.sdc_track_index == 82
    types = scene.tracks.object_type
    assert scene.tracks.num_tracks == 83
    assert [int(np.sum(types == t)) for t in (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST)] == [
        70,
        10,
        3,
    ]
    assert scene.tracks_to_predict.tolist() == [72, 43, 42]
    assert scene.difficulty.tolist() == [1, 1, 2]
    assert scene.objects_of_interest.tolist() == []
    kinds = scene.roadgraph.kind
    counts = {k.name: int(np.sum(kinds == k)) for k in MapFeatureKind}
    assert counts == {
        "LANE": 199,
        "ROAD_LINE": 59,
        "ROAD_EDGE": 28,
        "STOP_SIGN": 8,
        "CROSSWALK": 4,
        "SPEED_BUMP": 3,
        "DRIVEWAY": 0,
    }
    assert scene.signals.num_steps == 91
    assert len(real_record) == 952_947


@pytest.mark.etl
def test_real_fixture_equals_official_parse_field_by_field(real_record):
    from waymo_open_dataset.protos import scenario_pb2

    assert_scene_matches_proto(scene_from_scenario_bytes(real_record), scenario_pb2.Scenario.FromString(real_record))


@pytest.mark.etl
@pytest.mark.parametrize("num_steps", [91, 11])
def test_encoded_scene_parses_officially_to_the_same_values(num_steps):
    from waymo_open_dataset.protos import scenario_pb2

    scene = make_scene(num_steps)
    data = scenario_bytes_from_scene(scene)
    assert_scene_matches_proto(scene, scenario_pb2.Scenario.FromString(data))
    # Canonical bytes: the official serializer writes exactly what we wrote.
    assert scenario_pb2.Scenario.FromString(data).SerializeToString() == data


@pytest.mark.parametrize("num_steps", [91, 11])
def test_encode_decode_round_trip_is_exact(num_steps):
    scene = make_scene(num_steps)
    assert_scenes_equal(scene_from_scenario_bytes(scenario_bytes_from_scene(scene)), scene)


def test_real_fixture_round_trips_through_our_encoder(real_record):
    scene = scene_from_scenario_bytes(real_record)
    assert_scenes_equal(scene_from_scenario_bytes(scenario_bytes_from_scene(scene)), scene)


@pytest.mark.etl
def test_unusual_but_valid_layouts_decode_on_the_fast_path(real_record):
    """Field orders, packings and partial points the official writer never makes still decode."""
    from waymo_open_dataset.protos import scenario_pb2

    proto = scenario_pb2.Scenario.FromString(real_record)
    # A map point without z (proto2: the field is absent), in a lane and in a crosswalk.
    lane = next(f for f in proto.map_features if f.HasField("lane"))
    lane.lane.polyline[3].ClearField("z")
    crosswalk = next(f for f in proto.map_features if f.HasField("crosswalk"))
    crosswalk.crosswalk.polygon[0].ClearField("x")
    # A lane with interpolating set, and a state with its fields out of order (below).
    lane.lane.interpolating = True
    data = proto.SerializeToString()
    # Reorder: append a duplicate of track 0's id *after* its states (last value wins).
    track = proto.tracks[0]
    track_bytes = track.SerializeToString()
    moved = track_bytes + b"\x08" + encode_varint(4242)
    old_field = b"\x12" + encode_varint(len(track_bytes)) + track_bytes
    new_field = b"\x12" + encode_varint(len(moved)) + moved
    assert data.count(old_field) == 1
    data = data.replace(old_field, new_field)
    # Timestamps packed instead of unpacked, placed at the end.
    stamps = b"".join(b"\x09" + struct.pack("<d", t) for t in proto.timestamps_seconds)
    assert data.startswith(stamps)
    packed = struct.pack(f"<{len(proto.timestamps_seconds)}d", *proto.timestamps_seconds)
    data = data[len(stamps) :] + b"\x0a" + encode_varint(len(packed)) + packed
    official = scenario_pb2.Scenario.FromString(data)
    assert official.tracks[0].id == 4242
    stats = {}
    scene = scene_from_scenario_bytes(data, stats=stats)
    assert_scene_matches_proto(scene, official)
    assert stats == {"slow_messages": 0}


def _decode(data: bytes):
    stats = {}
    scene = scene_from_scenario_bytes(data, stats=stats)
    assert stats["slow_messages"] == 0, "a valid encoding took the pure-Python path"
    return scene


@pytest.mark.etl
@pytest.mark.parametrize("layout", LAYOUTS)
def test_real_fixture_in_every_layout_decodes_like_the_official_parser(real_record, layout):
    from waymo_open_dataset.protos import scenario_pb2

    reference = scene_from_scenario_bytes(real_record)
    for seed in (0, 1) if layout == "shuffled" else (0,):
        data = relayout_scenario(real_record, layout, seed)
        assert (data == real_record) == (layout == "ascending")
        official = scenario_pb2.Scenario.FromString(data)
        scene = _decode(data)
        assert_scene_matches_proto(scene, official)
        assert_scenes_equal(scene, reference)


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("seed", range(6))
def test_every_layout_of_a_scene_decodes_to_the_identical_scene(layout, seed):
    """Property: any valid byte layout of the same values gives the same Scene (small scenes,
    many seeds; realistic generated scenes for a few)."""
    from kraken.synth import generate_scene

    scene = generate_scene(seed, "training", 0, 0) if seed < 2 else make_scene(91 if seed % 2 else 11)
    data = relayout_scenario(scenario_bytes_from_scene(scene), layout, seed)
    assert_scenes_equal(_decode(data), scene)


@pytest.mark.etl
@pytest.mark.parametrize("seed", range(3))
def test_shuffled_synthetic_scenes_match_the_official_parse(seed):
    from waymo_open_dataset.protos import scenario_pb2

    scene = make_scene()
    data = relayout_scenario(scenario_bytes_from_scene(scene), "shuffled", seed)
    assert_scene_matches_proto(_decode(data), scenario_pb2.Scenario.FromString(data))


def _len_field(number: int, payload: bytes) -> bytes:
    return encode_varint((number << 3) | 2) + encode_varint(len(payload)) + payload


def _lane_feature(feature_id: int, lane_fields: bytes) -> bytes:
    return _len_field(8, _len_field(3, lane_fields) + b"\x08" + encode_varint(feature_id))


@pytest.mark.etl
def test_edge_case_encodings_decode_like_the_official_parser():
    """Split and mixed packed runs, a field given twice, a known field with the wrong wire type
    (an unknown field to the parser), empty messages, an unknown top-level field."""
    from waymo_open_dataset.protos import scenario_pb2

    base = scenario_bytes_from_scene(make_scene())
    point = _len_field(8, b"\x09" + struct.pack("<d", 1.5) + b"\x11" + struct.pack("<d", -2.0))  # no z
    lane = (
        b"\x10\x07\x10\x01"  # type 7, then 1: the last wins
        + _len_field(9, encode_varint(300) + encode_varint(5))  # entry lanes packed in two runs,
        + b"\x48"
        + encode_varint(2**40)  # one unpacked between them,
        + _len_field(9, encode_varint(7))
        + _len_field(10, b"")  # an empty packed run
        + point
        + _len_field(8, b"")
        + point  # an empty MapPoint between two others
        + b"\x19"
        + struct.pack("<d", 3.0)  # field 3 (interpolating, a varint) as fixed64: unknown
        + _len_field(11, b"")  # an empty neighbour
        + _len_field(40000, b"anything")  # unknown, 3-byte tag
    )
    data = _len_field(2047, b"") + base + _lane_feature(99999, lane)
    official = scenario_pb2.Scenario.FromString(data)
    assert list(official.map_features[-1].lane.entry_lanes) == [300, 5, 2**40, 7]
    scene = _decode(data)
    assert_scene_matches_proto(scene, official)
    assert scene.roadgraph.type[-1] == 1 and scene.roadgraph.entry_lanes.row(
        scene.roadgraph.num_features - 1
    ).tolist() == [300, 5, 2**40, 7]


def test_malformed_messages_take_the_python_path_and_are_counted():
    data = scenario_bytes_from_scene(make_scene()) + _lane_feature(5, b"\x10\x01\x0f\x00")  # wire type 7
    stats = {}
    err = _raises_with(data, stats)
    assert err.kind == "not_a_scenario" and err.field == "map_features" and "wire type 7" in str(err)
    assert stats["slow_messages"] >= 1
    stats = {}
    scene_from_scenario_bytes(scenario_bytes_from_scene(make_scene()), stats=stats)
    assert stats == {"slow_messages": 0}


def _raises_with(data: bytes, stats: dict) -> RecordError:
    with pytest.raises(RecordError) as info:
        scene_from_scenario_bytes(data, path="bad.tfrecord", record=3, stats=stats)
    assert "bad.tfrecord" in str(info.value) and "record 3" in str(info.value)
    return info.value


def _reencoded(scene, **changes) -> bytes:
    return scenario_bytes_from_scene(replace(scene, **changes))


def _raises(data: bytes, kind: str, field_part: str | None = None) -> RecordError:
    with pytest.raises(RecordError) as info:
        scene_from_scenario_bytes(data, path="some/file.tfrecord", record=7)
    err = info.value
    assert err.kind == kind, str(err)
    assert "some/file.tfrecord" in str(err) and "record 7" in str(err)
    if field_part is not None:
        assert err.field is not None and field_part in err.field, str(err)
    return err


def test_bytes_that_are_not_a_scenario_get_a_clear_error():
    rng = np.random.default_rng(0)
    _raises(rng.bytes(5000), "not_a_scenario")
    _raises(b"", "not_a_scenario", "scenario_id")
    # A well-formed protobuf of another type: a tf.train.Example-like message.
    example = b"\x0a" + encode_varint(12) + b"\x0a\x0a\x0a\x03key\x12\x03val"
    _raises(example, "not_a_scenario")


def test_truncated_scenario_bytes_name_the_broken_field():
    data = scenario_bytes_from_scene(make_scene())
    err = _raises(data[: len(data) // 2], "not_a_scenario")
    assert "not a valid Scenario proto" in str(err)


def test_missing_sdc_is_reported():
    scene = make_scene()
    data = scenario_bytes_from_scene(scene)
    sdc_field = b"\x30" + encode_varint(scene.sdc_track_index)
    assert data.count(sdc_field) == 1
    _raises(data.replace(sdc_field, b""), "missing_field", "sdc_track_index")
    _raises(_reencoded(scene, sdc_track_index=-1), "missing_field", "sdc_track_index")


def test_indices_out_of_range_are_reported():
    scene = make_scene()
    _raises(_reencoded(scene, sdc_track_index=3), "out_of_range", "sdc_track_index")
    _raises(_reencoded(scene, tracks_to_predict=np.array([0, 9], np.int32)), "out_of_range", "tracks_to_predict[1]")
    _raises(_reencoded(scene, objects_of_interest=np.array([7, 999], np.int32)), "out_of_range", "objects_of_interest")
    _raises(_reencoded(scene, current_time_index=91), "out_of_range", "current_time_index")


@pytest.mark.parametrize("value", [5, 9, 127, -1])
def test_an_object_type_outside_the_enum_is_out_of_range(value):
    scene = make_scene()
    types = scene.tracks.object_type.copy()
    types[1] = value
    err = _raises(
        _reencoded(scene, tracks=replace(scene.tracks, object_type=types)), "out_of_range", "tracks[1].object_type"
    )
    assert str(value) in str(err)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 3e7])
def test_bad_track_coordinates_are_reported(value):
    scene = make_scene()
    x = scene.tracks.x.copy()
    x[1, 50] = value
    err = _raises(
        _reencoded(scene, tracks=replace(scene.tracks, x=x)),
        "out_of_range" if np.isfinite(value) else "non_finite",
        "tracks[1].states[50].center_x",
    )
    assert str(value) in str(err) or "inf" in str(err)


def test_bad_coordinates_in_invalid_states_are_ignored():
    scene = make_scene()
    x = scene.tracks.x.copy()
    x[1, 31] = np.nan  # step 31 of track 1 is not valid
    scene_from_scenario_bytes(_reencoded(scene, tracks=replace(scene.tracks, x=x)))


def test_bad_map_and_signal_coordinates_are_reported():
    scene = make_scene()
    points = scene.roadgraph.points.values.copy()
    row = 5  # the crosswalk
    points[scene.roadgraph.points.offsets[row] + 2, 1] = np.nan
    rg = replace(scene.roadgraph, points=replace(scene.roadgraph.points, values=points))
    _raises(_reencoded(scene, roadgraph=rg), "non_finite", "map_features[5] point 2.y")
    stop = scene.signals.stop_point.copy()
    stop[12, 0] = np.inf
    _raises(
        _reencoded(scene, signals=replace(scene.signals, stop_point=stop)),
        "non_finite",
        "dynamic_map_states[12].lane_states[0].stop_point.x",
    )


def test_a_track_with_the_wrong_number_of_states_is_reported():
    scene = make_scene()
    data = scenario_bytes_from_scene(scene)
    stamp = b"\x09" + struct.pack("<d", scene.timestamps[-1])
    assert data.count(stamp) == 1
    _raises(data.replace(stamp, b""), "not_a_scenario", "tracks[0].states")


def test_testing_split_records_have_eleven_steps():
    scene = scene_from_scenario_bytes(scenario_bytes_from_scene(make_scene(11)))
    assert scene.num_steps == 11 and scene.tracks.valid.shape == (3, 11)


def test_empty_map_decodes_and_is_visible():
    scene = make_scene()
    rg = scene.roadgraph
    empty = type(rg)(
        id=rg.id[:0],
        kind=rg.kind[:0],
        type=rg.type[:0],
        points=type(rg.points)(np.zeros(1, np.int64), rg.points.values[:0]),
        speed_limit_mph=rg.speed_limit_mph[:0],
        interpolating=rg.interpolating[:0],
        **{name: type(rg.points)(np.zeros(1, np.int64), getattr(rg, name).values[:0]) for name in ROADGRAPH_LINKS},
    )
    decoded = scene_from_scenario_bytes(_reencoded(scene, roadgraph=empty))
    assert decoded.roadgraph.num_features == 0  # the featurizer decides whether that is usable


@pytest.mark.parametrize("seed", range(4))
def test_corrupted_bytes_give_a_record_error_or_a_scene_never_a_crash(seed):
    """Byte flips, cuts and insertions anywhere: the decoder answers with RecordError or a Scene."""
    from kraken.synth import generate_scene

    rng = np.random.default_rng(seed)
    data = scenario_bytes_from_scene(generate_scene(seed, "training", 0, 0) if seed % 2 else make_scene())
    for _ in range(150):
        mutated = bytearray(data)
        for _ in range(rng.integers(1, 6)):
            where = int(rng.integers(0, len(mutated)))
            action = rng.integers(0, 3)
            if action == 0:
                mutated[where] = int(rng.integers(0, 256))
            elif action == 1:
                del mutated[where : where + int(rng.integers(1, 50))]
            else:
                mutated[where:where] = rng.bytes(int(rng.integers(1, 20)))
        try:
            scene_from_scenario_bytes(bytes(mutated), path="fuzz", record=0)
        except RecordError as err:
            assert "fuzz" in str(err) and err.kind in RecordError.KINDS


# Found by tools/fuzz_pipeline.py: inputs the decoder passed on that broke what came after it.


@pytest.mark.parametrize("scenario_id", ["5fa0adad.2bbb820b", "a/b", "nul\x00x", "x" * 300, "new\nline", "café", " "])
def test_a_scenario_id_that_cannot_name_a_sample_is_out_of_range(scenario_id):
    """Once a FormatError of the sample writer (a dot), a run stopped by the tar writer ("name is
    too long"), or a shard whose members are named "nul" (NUL ends a tar name)."""
    err = _raises(_reencoded(make_scene(), scenario_id=scenario_id), "out_of_range", "scenario_id")
    assert "16 hex digits" in str(err)


def test_an_empty_scenario_id_is_a_missing_field():
    _raises(_reencoded(make_scene(), scenario_id=""), "missing_field", "scenario_id")


def test_scenario_ids_of_64_plain_characters_decode():
    for scenario_id in ("0123456789abcdef", "raster-test", "A_" * 32):
        assert scene_from_scenario_bytes(_reencoded(make_scene(), scenario_id=scenario_id)).scenario_id == scenario_id


@pytest.mark.parametrize(
    "name,proto_name",
    [
        ("heading", "heading"),
        ("vx", "velocity_x"),
        ("vy", "velocity_y"),
        ("length", "length"),
        ("width", "width"),
        ("height", "height"),
    ],
)
@pytest.mark.parametrize("value", [np.inf, -np.inf])
def test_an_infinite_size_heading_or_velocity_in_a_valid_state_is_non_finite(name, proto_name, value):
    """Once passed on: an inf heading became NaN in the sample's future, an inf velocity or size
    inf in its current state."""
    scene = make_scene()
    column = getattr(scene.tracks, name).copy()
    column[1, scene.current_time_index] = value
    err = _raises(
        _reencoded(scene, tracks=replace(scene.tracks, **{name: column})),
        "non_finite",
        f"tracks[1].states[{scene.current_time_index}].{proto_name}",
    )
    assert "must be finite" in str(err)


def test_huge_but_finite_sizes_and_velocities_decode():
    scene = make_scene()
    big = np.float32(3e38)
    tracks = replace(scene.tracks, vx=np.full_like(scene.tracks.vx, big), length=np.full_like(scene.tracks.length, big))
    decoded = scene_from_scenario_bytes(_reencoded(scene, tracks=tracks))
    assert decoded.tracks.vx.max() == big
