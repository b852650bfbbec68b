"""tf.Example records: the wire decoder against TensorFlow's parser, the conversion, bad records."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kraken.errors import RecordError
from kraken.synth.scenario import generate_scene
from kraken.synth.tf_example import (
    example_bytes_from_features,
    tf_example_bytes_from_scene,
    tf_example_features_from_scene,
)
from kraken.womd.records import peek_scenario_id, record_format, scene_from_record
from kraken.womd.tf_example import is_tf_example, parse_example, scene_from_tf_example_bytes

# Scenes of the three splits from several seeds: the class of input, not one example.
SCENES = [("training", 0, 0), ("validation", 3, 1), ("testing", 5, 2), ("training", 11, 3)]


def _scene(split, seed, index):
    return generate_scene(seed, split, 0, index)


def _real_scene(path):
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.tfrecord import read_records

    return scene_from_scenario_bytes(next(iter(read_records(str(path)))).data)


def assert_agents_equal(scenario_scene, example_scene):
    """The agents of one scene read from both formats: equal within float32 rounding."""
    a, b = scenario_scene.tracks, example_scene.tracks
    assert example_scene.scenario_id == scenario_scene.scenario_id
    row_of = {int(i): r for r, i in enumerate(a.id)}
    rows = np.array([row_of[int(i)] for i in b.id])
    steps = example_scene.num_steps
    assert steps == scenario_scene.num_steps
    assert example_scene.current_time_index == scenario_scene.current_time_index
    np.testing.assert_array_equal(b.object_type, a.object_type[rows])
    valid = a.valid[rows, :steps]
    np.testing.assert_array_equal(b.valid, valid)
    for name in ("x", "y", "z", "length", "width", "height", "heading", "vx", "vy"):
        np.testing.assert_array_equal(
            getattr(b, name)[valid].astype(np.float32),
            getattr(a, name)[rows, :steps][valid].astype(np.float32),
            err_msg=name,
        )
    assert b.id[example_scene.sdc_track_index] == a.id[scenario_scene.sdc_track_index]
    want = dict(zip(a.id[scenario_scene.tracks_to_predict].tolist(), scenario_scene.difficulty.tolist()))
    got = dict(zip(b.id[example_scene.tracks_to_predict].tolist(), example_scene.difficulty.tolist()))
    # Waymo keeps the tracks_to_predict valid at the current step (WOMD's all are).
    assert got == {k: v for k, v in want.items() if a.valid[row_of[k], scenario_scene.current_time_index]}
    assert set(example_scene.objects_of_interest.tolist()) == set(scenario_scene.objects_of_interest.tolist())
    np.testing.assert_allclose(example_scene.timestamps, scenario_scene.timestamps[:steps], atol=2e-6)
    # Agents beyond the 128 slots are the context agents farthest from the SDC.
    assert b.num_tracks == min(128, a.num_tracks)


@pytest.mark.parametrize("split,seed,index", SCENES)
def test_a_scene_reads_the_same_from_both_formats(split, seed, index):
    scene = _scene(split, seed, index)
    assert_agents_equal(scene, scene_from_tf_example_bytes(tf_example_bytes_from_scene(scene)))


def test_the_real_scene_reads_the_same_from_both_formats(womd_fixture_path):
    scene = _real_scene(womd_fixture_path)
    example = scene_from_tf_example_bytes(tf_example_bytes_from_scene(scene))
    assert_agents_equal(scene, example)
    # Every map feature survives the sampling, with its id and kind; points are 1 m apart.
    assert sorted(example.roadgraph.id.tolist()) == sorted(scene.roadgraph.id.tolist())
    kinds = dict(zip(scene.roadgraph.id.tolist(), scene.roadgraph.kind.tolist()))
    assert all(kinds[i] == k for i, k in zip(example.roadgraph.id.tolist(), example.roadgraph.kind.tolist()))
    assert not example.roadgraph.speed_limit_mph.any()


def test_roadgraph_sample_count_comes_from_the_record():
    scene = _scene("training", 2, 0)
    for samples in (20000, 30000, 1000):
        features = parse_example(tf_example_bytes_from_scene(scene, max_roadgraph_samples=samples))
        assert len(features["roadgraph_samples/xyz"]) == 3 * samples
        decoded = scene_from_tf_example_bytes(tf_example_bytes_from_scene(scene, max_roadgraph_samples=samples))
        assert decoded.roadgraph.num_points == min(samples, int(features["roadgraph_samples/valid"].sum()))
    # A truncated roadgraph keeps the priority order: lanes first.
    small = scene_from_tf_example_bytes(tf_example_bytes_from_scene(scene, max_roadgraph_samples=1000))
    assert set(small.roadgraph.kind.tolist()) == {3}


def test_any_feature_order_and_unpacked_lists_decode_the_same():
    scene = _scene("training", 4, 1)
    features = tf_example_features_from_scene(scene)
    want = scene_from_tf_example_bytes(example_bytes_from_features(features))
    from kraken.womd import wire

    def field(number, payload):
        return bytes([(number << 3) | wire.LEN]) + wire.encode_varint(len(payload)) + payload

    entries = []
    for key in sorted(features, reverse=True):
        value = features[key]
        if isinstance(value, list):
            body = field(1, b"".join(field(1, v) for v in value))
        elif value.dtype == np.float32:  # unpacked: one fixed32 field per value
            body = field(2, b"".join(b"\x0d" + v.tobytes() for v in value.astype("<f4")))
        else:  # unpacked varints, and the list split across two fields
            half = len(value) // 2
            body = field(
                3,
                b"".join(b"\x08" + wire.encode_varint(int(v)) for v in value[:half])
                + field(1, b"".join(wire.encode_varint(int(v)) for v in value[half:])),
            )
        entries.append(field(1, field(1, key.encode()) + field(2, body)))
    data = field(1, b"".join(entries))
    got = scene_from_tf_example_bytes(data)
    assert_agents_equal(scene, got)
    np.testing.assert_array_equal(got.roadgraph.points.values, want.roadgraph.points.values)
    assert record_format(data) == "tf_example"


def test_formats_are_told_apart_from_the_first_bytes(womd_fixture_path):
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import read_records

    scene = _scene("validation", 1, 0)
    example = tf_example_bytes_from_scene(scene)
    real = next(iter(read_records(str(womd_fixture_path)))).data
    for data in (scenario_bytes_from_scene(scene), real):
        assert not is_tf_example(data) and record_format(data) == "scenario"
    assert is_tf_example(example) and is_tf_example(example[:16], len(example))
    assert peek_scenario_id(example) == scene.scenario_id
    assert peek_scenario_id(real) == "637f20cafde22ff8"
    with pytest.raises(RecordError, match="is a Scenario, but the file's first record is a tf.Example") as err:
        scene_from_record(real, "tf_example", path="f.tfrecord", record=3, auto=True)
    assert err.value.kind == "mixed_formats" and err.value.record == 3
    with pytest.raises(RecordError, match="is a tf.Example, not a Scenario"):
        scene_from_record(example, "scenario", path="f.tfrecord", record=0)


def _broken(change, seed=6):
    features = tf_example_features_from_scene(_scene("training", seed, 0))
    change(features)
    return example_bytes_from_features(features)


def _drop(key):
    return lambda f: f.pop(key)


def _cut(key, n):
    return lambda f: f.__setitem__(key, f[key][:-n])


def _nan_in_valid_state(f):
    valid = np.flatnonzero(f["state/past/valid"] == 1)
    f["state/past/x"] = f["state/past/x"].copy()
    f["state/past/x"][valid[3]] = np.nan


def _as_ints(key):
    return lambda f: f.__setitem__(key, f[key].astype(np.int64))


@pytest.mark.parametrize(
    "change,kind,field",
    [
        (_drop("state/current/x"), "missing_field", "state/current/x"),
        (_drop("roadgraph_samples/xyz"), "missing_field", "roadgraph_samples/xyz"),
        (_drop("scenario/id"), "missing_field", "scenario/id"),
        (_drop("state/is_sdc"), "missing_field", "state/is_sdc"),
        (_cut("state/future/y", 7), "wrong_shape", "state/future/y"),
        (_cut("roadgraph_samples/valid", 1), "wrong_shape", "roadgraph_samples/valid"),
        (_cut("traffic_light_state/past/state", 16), "wrong_shape", "traffic_light_state/past/state"),
        (_as_ints("state/current/bbox_yaw"), "wrong_shape", "state/current/bbox_yaw"),
        (_nan_in_valid_state, "non_finite", "state/past/x["),
    ],
)
def test_bad_records_name_the_feature(change, kind, field):
    data = _broken(change)
    with pytest.raises(RecordError) as err:
        scene_from_tf_example_bytes(data, path="some.tfrecord", record=4)
    assert err.value.kind == kind
    assert err.value.field.startswith(field)
    assert "some.tfrecord" in str(err.value) and "record 4" in str(err.value)


def test_bytes_that_are_no_example_are_refused():
    rng = np.random.default_rng(0)
    good = tf_example_bytes_from_scene(_scene("training", 7, 0))
    for _ in range(20):
        data = bytearray(good[: rng.integers(20, len(good))])
        with pytest.raises(RecordError):
            scene_from_tf_example_bytes(bytes(data), path="cut", record=0)


@pytest.mark.etl
@pytest.mark.parametrize("samples", [20000, 30000])
def test_features_equal_tensorflows_parse_with_the_official_spec(samples, womd_fixture_path):
    """Field by field against tf.io.parse_single_example with the tutorial's feature spec."""
    import tensorflow as tf

    from tests.kraken.womd.tf_example_spec import features_description

    records = [tf_example_bytes_from_scene(_scene(*s), max_roadgraph_samples=samples) for s in SCENES[:3]]
    records.append(tf_example_bytes_from_scene(_real_scene(womd_fixture_path), max_roadgraph_samples=samples))
    spec = features_description(samples)
    for data in records:
        ours = parse_example(data)
        theirs = tf.io.parse_single_example(data, spec)
        for key in spec:
            want = theirs[key].numpy()
            np.testing.assert_array_equal(ours[key].reshape(want.shape), want, err_msg=key)
        # Every other feature too, read with TensorFlow's own proto classes.
        proto = tf.train.Example.FromString(data)
        assert set(proto.features.feature) == set(ours)
        for key, feature in proto.features.feature.items():
            kind = feature.WhichOneof("kind")
            want = list(getattr(feature, kind).value)
            got = ours[key] if kind == "bytes_list" else ours[key].tolist()
            if kind == "float_list":
                want = np.array(want, np.float32).tolist()
            assert got == want, key


@pytest.mark.etl
def test_tensorflows_serialization_decodes_to_the_same_scene():
    """Bytes written by TensorFlow's protobuf (its own layout and field order) read the same."""
    import tensorflow as tf

    scene = _scene("validation", 8, 2)
    features = tf_example_features_from_scene(scene)
    proto = tf.train.Example()
    for key in sorted(features, key=lambda k: k[::-1]):
        value = features[key]
        entry = proto.features.feature[key]
        if isinstance(value, list):
            entry.bytes_list.value.extend(value)
        elif value.dtype == np.float32:
            entry.float_list.value.extend(value.tolist())
        else:
            entry.int64_list.value.extend(value.tolist())
    data = proto.SerializeToString()
    assert_agents_equal(scene, scene_from_tf_example_bytes(data))


def test_timestamps_come_from_the_agents_when_no_signal_step_has_one():
    from kraken.scene import Ragged, TrafficSignals
    from tests.helpers import replace

    scene = _scene("training", 9, 0)
    no_signals = TrafficSignals(
        Ragged(np.zeros(1, np.int64), np.zeros(0, np.int64)), np.zeros(0, np.int8), np.zeros((0, 3))
    )
    scene = replace(scene, signals=no_signals)
    decoded = scene_from_tf_example_bytes(tf_example_bytes_from_scene(scene))
    assert decoded.signals.lane.offsets[-1] == 0 and decoded.signals.num_steps == scene.num_steps
    np.testing.assert_allclose(decoded.timestamps, scene.timestamps, atol=2e-6)


@pytest.mark.parametrize("compression", [None, "GZIP"])
def test_a_files_format_comes_from_its_first_record(tmp_path, compression):
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.records import file_format, resolve_format
    from kraken.womd.tfrecord import write_records

    scene = _scene("training", 12, 0)
    example, scenario = tf_example_bytes_from_scene(scene), scenario_bytes_from_scene(scene)
    write_records(str(tmp_path / "a"), [example, scenario], compression)
    write_records(str(tmp_path / "b"), [scenario, example], compression)
    write_records(str(tmp_path / "empty"), [], compression)
    assert file_format(str(tmp_path / "a")) == "tf_example"
    assert file_format(str(tmp_path / "b")) == "scenario"
    assert file_format(str(tmp_path / "empty")) is None
    assert resolve_format("auto", str(tmp_path / "a")) == "tf_example"
    assert resolve_format("scenario", str(tmp_path / "a")) == "scenario"
    with pytest.raises(ValueError, match="input_format"):
        resolve_format("tfexample", str(tmp_path / "a"))


def test_a_scenario_id_that_cannot_name_a_sample_is_refused():
    """Found by tools/fuzz_pipeline.py (as for Scenario records: kraken.womd.decode.check_scene)."""
    for scenario_id, kind in (("a.b", "out_of_range"), ("x" * 65, "out_of_range"), ("", "missing_field")):
        data = tf_example_bytes_from_scene(dataclasses.replace(_scene("training", 0, 0), scenario_id=scenario_id))
        with pytest.raises(RecordError) as err:
            scene_from_tf_example_bytes(data, path="some.tfrecord", record=2)
        assert (err.value.kind, err.value.field, err.value.record) == (kind, "scenario_id", 2)


def _with_long_future(features: dict, future_steps: int, agent_slots: int = 4) -> dict:
    """The features with `future_steps` future steps (the 80 repeated) for a few agent slots and
    one signal slot, a record of a few MB; the future's times are the signals' (the agents' are
    unknown), every 97th unknown too."""
    slots, lights = len(features["state/id"]), len(features["traffic_light_state/current/state"])
    keep = sorted({int(np.flatnonzero(features["state/is_sdc"] == 1)[0]), *range(agent_slots - 1)})
    out = dict(features)
    for key, value in features.items():
        parts = key.split("/")
        if parts[0] == "state":
            value = np.asarray(value).reshape(slots, -1)[keep]
            if parts[1] == "future":
                value = np.resize(value.T, (future_steps, len(keep))).T
                if parts[2] == "timestamp_micros":
                    value = np.full_like(value, -1)
            out[key] = value.reshape(-1)
        elif parts[0] == "traffic_light_state":
            rows = {"past": 10, "current": 1, "future": 80}[parts[1]]
            value = np.asarray(value).reshape(rows, -1)
            value = value[:, :1] if value.shape[1] == lights else value
            if parts[1] == "future":
                value = np.resize(value, (future_steps, value.shape[1]))
                if parts[2] == "timestamp_micros":
                    value[::97] = -1
            out[key] = value.reshape(-1)
    return out


def test_thousands_of_steps_with_unknown_timestamps_cost_memory_in_proportion():
    """Found by probing tools/fuzz_pipeline.py's memory bound: the nearest known step of each
    unknown one came from a steps x known-steps matrix, 1 GB for a 3 MB record of 8000 steps."""
    import tracemalloc

    future = 8000
    data = example_bytes_from_features(
        _with_long_future(tf_example_features_from_scene(_scene("training", 0, 0)), future)
    )
    assert len(data) < 4e6
    tracemalloc.start()
    try:
        scene = scene_from_tf_example_bytes(data)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert scene.num_steps == 11 + future
    assert peak < 100 * 2**20, peak
    # An unknown step is 0.1 s after the known one before it (the nearest, and earlier on a tie).
    unknown = 11 + np.arange(97, future - 1, 97)
    np.testing.assert_allclose(scene.timestamps[unknown], scene.timestamps[unknown - 1] + 0.1, atol=1e-9)
