"""Hand-built scenes and proto comparisons shared by the tests."""

from __future__ import annotations

import dataclasses

import numpy as np

from kraken.scene import (
    Difficulty,
    LaneType,
    MapFeatureKind,
    ObjectType,
    Ragged,
    RoadEdgeType,
    RoadGraph,
    RoadLineType,
    Scene,
    SignalState,
    Tracks,
    TrafficSignals,
)


def straight_track(x0, y0, heading, speed, num_steps, dt=0.1):
    """Positions of an agent moving straight at constant speed."""
    t = np.arange(num_steps) * dt
    return x0 + np.cos(heading) * speed * t, y0 + np.sin(heading) * speed * t


def make_scene(num_steps: int = 91, origin=(1000.0, -2000.0)) -> Scene:
    """A small scene with one map feature of every kind and three agents of three types."""
    ox, oy = origin
    n = 3
    headings = np.array([0.0, np.pi / 2, np.pi / 4])
    speeds = np.array([10.0, 1.2, 4.0])
    x = np.zeros((n, num_steps))
    y = np.zeros((n, num_steps))
    for i in range(n):
        x[i], y[i] = straight_track(ox + 5.0 * i, oy - 3.0 * i, headings[i], speeds[i], num_steps)
    valid = np.ones((n, num_steps), bool)
    valid[1, 30:33] = False  # a gap
    valid[2, :5] = False  # enters late
    z = np.full((n, num_steps), -184.5)

    def f32(a):
        return np.asarray(a, np.float32)

    tracks = Tracks(
        id=np.array([7, 11, 13], np.int32),
        object_type=np.array([ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST], np.int8),
        x=np.where(valid, x, 0.0),
        y=np.where(valid, y, 0.0),
        z=z,
        length=f32(np.where(valid, np.array([4.7, 0.8, 1.9])[:, None], 0)),
        width=f32(np.where(valid, np.array([2.1, 0.8, 0.7])[:, None], 0)),
        height=f32(np.where(valid, np.array([1.6, 1.8, 1.7])[:, None], 0)),
        heading=f32(np.where(valid, headings[:, None], 0)),
        vx=f32(np.where(valid, (np.cos(headings) * speeds)[:, None], 0)),
        vy=f32(np.where(valid, (np.sin(headings) * speeds)[:, None], 0)),
        valid=valid,
    )
    lane_a = np.stack([ox + np.arange(0, 20, 0.5), np.full(40, oy), np.full(40, -184.6)], -1)
    lane_b = np.stack([ox + 20 + np.arange(0, 10, 0.5), np.full(20, oy), np.full(20, -184.7)], -1)
    line = lane_a + [0, 1.8, 0]
    edge = lane_a + [0, -5.0, 0]

    def square(cx, cy, s):
        return np.array([[cx, cy, -184], [cx + s, cy, -184], [cx + s, cy + s, -184], [cx, cy + s, -184]], float)

    features = [
        # (id, kind, type, points, speed, entry, exit, stop lanes)
        (100, MapFeatureKind.LANE, LaneType.SURFACE_STREET, lane_a, 25.0, [], [101], []),
        (101, MapFeatureKind.LANE, LaneType.BIKE_LANE, lane_b, 0.0, [100], [], []),
        (200, MapFeatureKind.ROAD_LINE, RoadLineType.SOLID_DOUBLE_YELLOW, line, 0.0, [], [], []),
        (300, MapFeatureKind.ROAD_EDGE, RoadEdgeType.BOUNDARY, edge, 0.0, [], [], []),
        (400, MapFeatureKind.STOP_SIGN, 0, np.array([[ox + 19.0, oy - 2.0, -184.6]]), 0.0, [], [], [100, 101]),
        (500, MapFeatureKind.CROSSWALK, 0, square(ox + 20, oy - 4, 3.0), 0.0, [], [], []),
        (600, MapFeatureKind.SPEED_BUMP, 0, square(ox + 5, oy - 1, 1.0), 0.0, [], [], []),
        (700, MapFeatureKind.DRIVEWAY, 0, square(ox + 8, oy + 6, 4.0), 0.0, [], [], []),
    ]
    f = len(features)
    empty = [[] for _ in range(f)]
    left_neighbors = list(empty)
    left_neighbors[0] = [[101, 0, 39, 0, 19]]
    right_boundaries = list(empty)
    right_boundaries[0] = [[0, 39, 300, RoadEdgeType.BOUNDARY], [5, 10, 200, RoadLineType.SOLID_DOUBLE_YELLOW]]
    roadgraph = RoadGraph(
        id=np.array([r[0] for r in features], np.int64),
        kind=np.array([r[1] for r in features], np.int8),
        type=np.array([r[2] for r in features], np.int8),
        points=Ragged.from_rows([r[3] for r in features], np.float64, (3,)),
        speed_limit_mph=np.array([r[4] for r in features], np.float64),
        interpolating=np.array([False, True] + [False] * (f - 2)),
        entry_lanes=Ragged.from_rows([r[5] for r in features], np.int64),
        exit_lanes=Ragged.from_rows([r[6] for r in features], np.int64),
        stop_sign_lanes=Ragged.from_rows([r[7] for r in features], np.int64),
        left_neighbors=Ragged.from_rows(left_neighbors, np.int64, (5,)),
        right_neighbors=Ragged.from_rows(empty, np.int64, (5,)),
        left_boundaries=Ragged.from_rows(empty, np.int64, (4,)),
        right_boundaries=Ragged.from_rows(right_boundaries, np.int64, (4,)),
    )
    # Lane 100 is controlled by a light that turns red at step 40.
    states = [[SignalState.GO if s < 40 else SignalState.STOP] for s in range(num_steps)]
    signals = TrafficSignals(
        lane=Ragged.from_rows([[100]] * num_steps, np.int64),
        state=np.array([s[0] for s in states], np.int8),
        stop_point=np.tile([[ox + 19.5, oy, -184.6]], (num_steps, 1)).astype(np.float64),
    )
    scene = Scene(
        scenario_id="00c0ffee00c0ffee",
        timestamps=np.arange(num_steps) * 0.1,
        current_time_index=10,
        sdc_track_index=0,
        tracks=tracks,
        roadgraph=roadgraph,
        signals=signals,
        tracks_to_predict=np.array([0, 2], np.int32),
        difficulty=np.array([Difficulty.LEVEL_1, Difficulty.LEVEL_2], np.int8),
        objects_of_interest=np.array([7, 13], np.int32),
    )
    scene.validate()
    return scene


def replace(obj, **changes):
    return dataclasses.replace(obj, **changes)


def assert_scenes_equal(a, b, path="scene") -> None:
    """Exact equality of two scenes, array by array (dtype included)."""
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            assert_scenes_equal(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype, (
            f"{path}: dtype {a.dtype} vs {getattr(b, 'dtype', type(b))}"
        )
        assert a.shape == b.shape, f"{path}: shape {a.shape} vs {b.shape}"
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), f"{path} differs"
    else:
        assert a == b, f"{path}: {a!r} vs {b!r}"


def assert_scene_matches_proto(scene: Scene, proto) -> None:
    """Checks every field of the scene model against an official `scenario_pb2.Scenario`."""
    assert scene.scenario_id == proto.scenario_id
    assert scene.timestamps.tolist() == list(proto.timestamps_seconds)
    assert scene.current_time_index == proto.current_time_index
    assert scene.sdc_track_index == proto.sdc_track_index
    assert scene.tracks_to_predict.tolist() == [r.track_index for r in proto.tracks_to_predict]
    assert scene.difficulty.tolist() == [r.difficulty for r in proto.tracks_to_predict]
    assert scene.objects_of_interest.tolist() == list(proto.objects_of_interest)

    t = scene.tracks
    assert t.id.tolist() == [tr.id for tr in proto.tracks]
    assert t.object_type.tolist() == [tr.object_type for tr in proto.tracks]
    names = {
        "x": "center_x",
        "y": "center_y",
        "z": "center_z",
        "length": "length",
        "width": "width",
        "height": "height",
        "heading": "heading",
        "vx": "velocity_x",
        "vy": "velocity_y",
        "valid": "valid",
    }
    for ours, theirs in names.items():
        dtype = getattr(t, ours).dtype
        expected = np.array([[getattr(s, theirs) for s in tr.states] for tr in proto.tracks], dtype)
        assert np.array_equal(getattr(t, ours), expected), f"tracks.{ours} differs from states.{theirs}"

    rg = scene.roadgraph
    assert rg.num_features == len(proto.map_features)
    for i, feature in enumerate(proto.map_features):
        which = feature.WhichOneof("feature_data")
        member = getattr(feature, which)
        where = f"map_features[{i}] ({which})"
        assert rg.id[i] == feature.id, where
        assert rg.kind[i] == MapFeatureKind[which.upper()], where
        if which == "stop_sign":
            points = [member.position] if member.HasField("position") else []
        else:
            points = list(getattr(member, "polyline", None) or getattr(member, "polygon", []))
        expected = np.array([[p.x, p.y, p.z] for p in points], np.float64).reshape(-1, 3)
        assert np.array_equal(rg.points.row(i), expected), f"{where} points"
        if which in ("lane", "road_line", "road_edge"):
            assert rg.type[i] == member.type, f"{where} type"
        if which == "lane":
            assert rg.speed_limit_mph[i] == member.speed_limit_mph, where
            assert rg.interpolating[i] == member.interpolating, where
            assert rg.entry_lanes.row(i).tolist() == list(member.entry_lanes), where
            assert rg.exit_lanes.row(i).tolist() == list(member.exit_lanes), where
            for side in ("left", "right"):
                neighbors = [
                    [n.feature_id, n.self_start_index, n.self_end_index, n.neighbor_start_index, n.neighbor_end_index]
                    for n in getattr(member, f"{side}_neighbors")
                ]
                assert getattr(rg, f"{side}_neighbors").row(i).tolist() == neighbors, f"{where} {side}_neighbors"
                bounds = [
                    [b.lane_start_index, b.lane_end_index, b.boundary_feature_id, b.boundary_type]
                    for b in getattr(member, f"{side}_boundaries")
                ]
                assert getattr(rg, f"{side}_boundaries").row(i).tolist() == bounds, f"{where} {side}_boundaries"
        else:
            for name in (
                "entry_lanes",
                "exit_lanes",
                "left_neighbors",
                "right_neighbors",
                "left_boundaries",
                "right_boundaries",
            ):
                assert len(getattr(rg, name).row(i)) == 0, f"{where} {name}"
        if which == "stop_sign":
            assert rg.stop_sign_lanes.row(i).tolist() == list(member.lane), where
        else:
            assert len(rg.stop_sign_lanes.row(i)) == 0, where

    sig = scene.signals
    assert sig.num_steps == len(proto.dynamic_map_states)
    for s, dms in enumerate(proto.dynamic_map_states):
        rows = slice(sig.lane.offsets[s], sig.lane.offsets[s + 1])
        assert sig.lane.values[rows].tolist() == [ls.lane for ls in dms.lane_states], f"signals step {s}"
        assert sig.state[rows].tolist() == [ls.state for ls in dms.lane_states], f"signals step {s}"
        points = [[ls.stop_point.x, ls.stop_point.y, ls.stop_point.z] for ls in dms.lane_states]
        assert sig.stop_point[rows].tolist() == points, f"signals step {s} stop points"
