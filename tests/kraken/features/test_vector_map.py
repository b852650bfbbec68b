"""The vector map a shard holds (map.ktb) against the official Scenario proto of the same bytes:
every map feature, point, attribute and history signal state, from Scenario and tf.Example input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kraken.features import AgentConfig, FeaturizeConfig, sample_from_scene
from kraken.format import decode_members, encode_members
from kraken.format.vector_map import POINT_UNIT
from kraken.scene import ROADGRAPH_LINKS, MapFeatureKind, Ragged
from kraken.synth.tf_example import PRIORITY, tf_example_bytes_from_scene
from kraken.synth.writer import scenario_records
from kraken.womd.encode import scenario_bytes_from_scene
from kraken.womd.records import absent_map_fields, scene_from_record
from kraken.womd.tfrecord import read_records
from tests.helpers import make_scene

pytestmark = pytest.mark.etl

# Points are rounded to the stored 1 cm, so a stored point lies within half of it of the proto's.
ROUNDING_M = POINT_UNIT / 2 + 1e-9
SEEDS = range(6)
# "helpers" is tests/helpers.make_scene: the one scene with an interpolating lane.
CASES = ["real", "helpers", *(f"seed{s}" for s in SEEDS)]
ATTRIBUTES = ("speed_limit_mph", "interpolating", *ROADGRAPH_LINKS)
SIGNALLED = "seed2"  # a synthetic scene with signals, stop signs and crosswalks
POLYGON_KINDS = (MapFeatureKind.CROSSWALK, MapFeatureKind.SPEED_BUMP, MapFeatureKind.DRIVEWAY)


def scenario_bytes(case: str, request) -> bytes:
    """The Scenario record of a case: the real WOMD one, or a synthetic scene as kraken synth writes it."""
    if case == "real":
        path = request.getfixturevalue("womd_fixture_path")
        return next(iter(read_records(str(path)))).data
    if case == "helpers":
        return scenario_bytes_from_scene(make_scene())
    return next(scenario_records(int(case.removeprefix("seed")), "training", 0, 1))


def stored_sample(data: bytes, fmt: str, config: FeaturizeConfig | None = None):
    """The sample as its shard holds it: featurized as the pipeline does, encoded and decoded."""
    config = FeaturizeConfig() if config is None else config
    sample = sample_from_scene(
        scene_from_record(data, fmt), config, input_format=fmt, absent_map_fields=absent_map_fields(fmt)
    )
    return decode_members(encode_members(sample))


def parse_proto(data: bytes):
    from waymo_open_dataset.protos import scenario_pb2

    proto = scenario_pb2.Scenario()
    proto.ParseFromString(data)
    return proto


def proto_features(proto) -> list[dict]:
    """What the vector map should hold of each map feature, read with the official protos only
    (points in the global frame)."""
    out = []
    for feature in proto.map_features:
        which = feature.WhichOneof("feature_data")
        member = getattr(feature, which)
        if which == "stop_sign":
            points = [member.position] if member.HasField("position") else []
        else:
            points = member.polygon if which in ("crosswalk", "speed_bump", "driveway") else member.polyline
        lane = member if which == "lane" else None
        out.append(
            {
                "id": feature.id,
                # The oneof member's field number, from the proto's own descriptor.
                "kind": feature.DESCRIPTOR.fields_by_name[which].number,
                "type": member.type if which in ("lane", "road_line", "road_edge") else 0,
                "points": np.array([[p.x, p.y, p.z] for p in points], np.float64).reshape(-1, 3),
                "speed_limit_mph": lane.speed_limit_mph if lane else 0.0,
                "interpolating": lane.interpolating if lane else False,
                "entry_lanes": list(lane.entry_lanes) if lane else [],
                "exit_lanes": list(lane.exit_lanes) if lane else [],
                "stop_sign_lanes": list(member.lane) if which == "stop_sign" else [],
                **{
                    f"{side}_neighbors": [
                        [
                            n.feature_id,
                            n.self_start_index,
                            n.self_end_index,
                            n.neighbor_start_index,
                            n.neighbor_end_index,
                        ]
                        for n in getattr(lane, f"{side}_neighbors")
                    ]
                    if lane
                    else []
                    for side in ("left", "right")
                },
                **{
                    f"{side}_boundaries": [
                        [b.lane_start_index, b.lane_end_index, b.boundary_feature_id, b.boundary_type]
                        for b in getattr(lane, f"{side}_boundaries")
                    ]
                    if lane
                    else []
                    for side in ("left", "right")
                },
            }
        )
    return out


def global_points(points: Ragged, origin) -> np.ndarray:
    """Scene-frame (x, y, z) back in the global frame: x, y plus meta.origin."""
    return points.values + np.array([origin[0], origin[1], 0.0])


def sample_features(sample) -> list[dict]:
    """proto_features' view of a sample's vector map."""
    rg = sample.roadgraph
    points = Ragged(rg.points.offsets, global_points(rg.points, sample.meta["origin"]))
    return [
        {
            "id": int(rg.id[i]),
            "kind": int(rg.kind[i]),
            "type": int(rg.type[i]),
            "points": points.row(i),
            "speed_limit_mph": float(rg.speed_limit_mph[i]),
            "interpolating": bool(rg.interpolating[i]),
            **{name: getattr(rg, name).row(i).tolist() for name in ATTRIBUTES[2:]},
        }
        for i in range(rg.num_features)
    ]


def where(feature: dict, i: int) -> str:
    return f"map_features[{i}] (id {feature['id']}, {MapFeatureKind(feature['kind']).name})"


def assert_map_matches_proto(sample, proto, tolerance: float = ROUNDING_M) -> None:
    """Every map feature of the proto in proto order: ids, kinds, types and attributes exact,
    every point within `tolerance` metres per coordinate."""
    got, want = sample_features(sample), proto_features(proto)
    assert [f["id"] for f in got] == [f["id"] for f in want], "map feature ids or their order"
    for i, (g, w) in enumerate(zip(got, want)):
        for name in ("kind", "type", *ATTRIBUTES):
            assert g[name] == w[name], f"{where(w, i)}: {name} {g[name]!r}, proto {w[name]!r}"
        assert g["points"].shape == w["points"].shape, (
            f"{where(w, i)}: {len(g['points'])} points, proto {len(w['points'])}"
        )
        off = np.abs(g["points"] - w["points"]).max(initial=0.0)
        assert off <= tolerance, f"{where(w, i)}: a point is {off * 100:.2f} cm off the proto's"


def history_states(proto, steps: int) -> list[list]:
    """(lane, state, stop point) of each of the `steps` steps up to the current one, oldest
    first; a step before the first or past the last dynamic_map_states has none."""
    rows = range(proto.current_time_index - steps + 1, proto.current_time_index + 1)
    return [
        [
            (s.lane, s.state, (s.stop_point.x, s.stop_point.y, s.stop_point.z))
            for s in proto.dynamic_map_states[t].lane_states
        ]
        if 0 <= t < len(proto.dynamic_map_states)
        else []
        for t in rows
    ]


def assert_signals_match_proto(sample, proto, tolerance: float = ROUNDING_M, slots: int | None = None) -> None:
    """The sample's signals are the proto's lane states of each history step (the first
    `slots` of a step when given), stop points within `tolerance`."""
    signals = sample.signals
    want = history_states(proto, signals.num_steps)
    assert signals.num_steps == sample.history.shape[1]
    stops = signals.stop_point + np.array([*sample.meta["origin"], 0.0])
    for k, states in enumerate(want):
        states = states[:slots]
        rows = slice(signals.lane.offsets[k], signals.lane.offsets[k + 1])
        step = f"signals history step {k} (scenario step {proto.current_time_index - signals.num_steps + 1 + k})"
        assert signals.lane.values[rows].tolist() == [s[0] for s in states], f"{step}: lanes"
        assert signals.state[rows].tolist() == [s[1] for s in states], f"{step}: states"
        off = np.abs(stops[rows] - np.array([s[2] for s in states]).reshape(-1, 3)).max(initial=0.0)
        assert off <= tolerance, f"{step}: a stop point is {off * 100:.2f} cm off the proto's"


@pytest.mark.parametrize("case", CASES)
def test_the_stored_vector_map_is_the_protos_map(case, request):
    data = scenario_bytes(case, request)
    proto = parse_proto(data)
    sample = stored_sample(data, "scenario")
    assert sample.meta["absent_map_fields"] == []
    assert_map_matches_proto(sample, proto)
    assert_signals_match_proto(sample, proto)


@pytest.mark.parametrize("history_steps", [1, 4, 25])
def test_signals_are_the_history_steps_up_to_the_current_one(history_steps, request):
    """Also a history longer than the record's past: the steps before the first are empty."""
    data = scenario_bytes(SIGNALLED, request)
    sample = stored_sample(data, "scenario", FeaturizeConfig(agents=AgentConfig(history_steps=history_steps)))
    assert sample.signals.num_steps == history_steps
    assert_signals_match_proto(sample, parse_proto(data))


def _shifted(sample, kind: MapFeatureKind | None, metres: float):
    """The sample with one point moved `metres` along y: the first point of the first feature of
    `kind`, or the first signal stop point (kind None)."""
    if kind is None:
        stop = sample.signals.stop_point.copy()
        stop[0, 1] += metres
        return dataclasses.replace(sample, signals=dataclasses.replace(sample.signals, stop_point=stop))
    rg = sample.roadgraph
    values = rg.points.values.copy()
    values[rg.points.offsets[np.flatnonzero(rg.kind == kind)[0]], 1] += metres
    return dataclasses.replace(sample, roadgraph=dataclasses.replace(rg, points=Ragged(rg.points.offsets, values)))


@pytest.mark.parametrize(
    "kind",
    [MapFeatureKind.LANE, MapFeatureKind.STOP_SIGN, MapFeatureKind.CROSSWALK, None],
    ids=["lane", "stop_sign", "crosswalk", "signal_stop_point"],
)
def test_a_point_2_cm_off_fails_the_comparison(kind, request):
    data = scenario_bytes(SIGNALLED, request)
    proto, sample = parse_proto(data), stored_sample(data, "scenario")
    check = assert_signals_match_proto if kind is None else assert_map_matches_proto
    check(sample, proto)
    with pytest.raises(AssertionError, match="cm off the proto's"):
        check(_shifted(sample, kind, 0.02), proto)


def conversion_points(kind: int, points: np.ndarray) -> np.ndarray:
    """The roadgraph samples Waymo's Scenario -> tf.Example conversion makes of a feature's
    points (scenario_conversion.cc, default config: 0.5 m source spacing, 1 m samples).

    Polylines: the sample at k metres falls on source point 2k (the spline's alpha is 0), so
    every second point is kept, and the last unless within 1 cm of the one before. Polygons:
    each side is cut into max(int(1 + length), 2) - 1 equal steps from its first vertex, then
    the first vertex closes it.
    """
    if kind in POLYGON_KINDS:
        samples = []
        for start, end in zip(points, np.roll(points, -1, axis=0)):
            steps = max(int(1 + np.linalg.norm(end - start)), 2) - 1
            samples.extend(start + (end - start) * j / steps for j in range(steps))
        return np.array([*samples, points[0]])
    kept = points[: len(points) - 1 : 2]
    if not len(kept) or np.sum((points[-1] - kept[-1]) ** 2) > 0.01**2:
        kept = np.concatenate([kept, points[-1:]])
    return kept


@pytest.mark.parametrize("case", CASES)
def test_the_tf_example_of_the_scene_gives_the_same_points(case, request):
    """The same scene as a tf.Example (kraken.synth.tf_example, Waymo's conversion rules): the
    features in the conversion's kind order, each point the conversion's sample of the proto's."""
    data = scenario_bytes(case, request)
    proto = parse_proto(data)
    example = tf_example_bytes_from_scene(scene_from_record(data, "scenario"))
    sample = stored_sample(example, "tf_example")
    # Positions are float32 in a tf.Example: add their rounding at the map's largest coordinate.
    largest = np.abs(global_points(sample.roadgraph.points, sample.meta["origin"])).max()
    tolerance = ROUNDING_M + float(np.spacing(np.float32(largest)))

    want = proto_features(proto)
    priority = {int(k): rank for rank, k in enumerate(PRIORITY)}
    order = sorted(range(len(want)), key=lambda i: priority.get(want[i]["kind"], len(priority)))
    got = sample_features(sample)
    assert [f["id"] for f in got] == [want[i]["id"] for i in order], "features in the conversion's kind order"
    for g, i in zip(got, order):
        w, at = want[i], where(want[i], i)
        assert (g["kind"], g["type"]) == (w["kind"], w["type"]), at
        expected = conversion_points(w["kind"], w["points"])
        assert g["points"].shape == expected.shape, f"{at}: {len(g['points'])} samples, expected {len(expected)}"
        off = np.abs(g["points"] - expected).max()
        assert off <= tolerance, f"{at}: a sample is {off * 100:.2f} cm off the conversion's"
    assert_signals_match_proto(sample, proto, tolerance, slots=16)  # the tf.Example's signal slots


@pytest.mark.parametrize("case", CASES[1:])
def test_absent_map_fields_name_exactly_what_a_tf_example_lacks(case, request):
    """meta.absent_map_fields lists every attribute the tf.Example sample leaves zero or empty,
    and only those."""
    data = scenario_bytes(case, request)
    example = stored_sample(tf_example_bytes_from_scene(scene_from_record(data, "scenario")), "tf_example")
    unset = {name for name in ATTRIBUTES if not any(f[name] for f in sample_features(example))}
    assert example.meta["absent_map_fields"] == sorted(unset)


def test_a_scenario_gives_every_attribute_a_tf_example_lacks(request):
    """The absent attributes are real losses: the synthetic Scenarios set each of them."""
    given = set()
    for case in CASES[1:]:
        features = sample_features(stored_sample(scenario_bytes(case, request), "scenario"))
        given |= {name for name in ATTRIBUTES if any(f[name] for f in features)}
    assert set(absent_map_fields("tf_example")) <= given
