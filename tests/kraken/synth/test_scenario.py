"""Synthetic scenes look like WOMD: sizes, validity, map, signals, SDC and prediction targets."""

import numpy as np
import pytest

from kraken.scene import LaneType, MapFeatureKind, ObjectType, RoadEdgeType, RoadLineType
from kraken.synth import generate_scene, scenario_id

NUM_SCENES = 12


@pytest.fixture(scope="module")
def scenes():
    return [generate_scene(7, "training", 0, i) for i in range(NUM_SCENES)]


def test_same_arguments_same_scene():
    a, b = generate_scene(3, "validation", 2, 5), generate_scene(3, "validation", 2, 5)
    assert a.scenario_id == b.scenario_id
    np.testing.assert_array_equal(a.tracks.x, b.tracks.x)
    np.testing.assert_array_equal(a.roadgraph.points.values, b.roadgraph.points.values)
    assert generate_scene(3, "validation", 2, 6).scenario_id != a.scenario_id


def test_scenario_id_is_16_lowercase_hex():
    sid = scenario_id(0, "training", 1, 2)
    assert len(sid) == 16 and all(c in "0123456789abcdef" for c in sid)


def test_bad_split_is_refused():
    with pytest.raises(ValueError, match="split should be one of"):
        generate_scene(0, "train", 0, 0)


def test_steps_and_timestamps(scenes):
    for scene in scenes:
        assert scene.num_steps == 91 and scene.current_time_index == 10
        np.testing.assert_allclose(scene.timestamps, np.arange(91) / 10)
        assert scene.signals.lane.num_rows == 91


def test_testing_split_has_11_steps_and_targets():
    for i in range(4):
        scene = generate_scene(0, "testing", 0, i)
        assert scene.num_steps == 11 and scene.tracks.num_steps == 11
        assert scene.signals.lane.num_rows == 11
        assert len(scene.tracks_to_predict) >= 1
        assert scene.tracks.valid[scene.tracks_to_predict, 10].all()


def test_track_counts_and_types(scenes):
    counts = [s.tracks.num_tracks for s in scenes]
    assert 60 <= np.median(counts) <= 160, "real WOMD: 40-250 tracks per scene, most about 100"
    assert min(counts) >= 20 and max(counts) <= 250
    types = np.concatenate([s.tracks.object_type for s in scenes])
    assert {ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST} <= set(types.tolist())
    assert np.mean(types == ObjectType.VEHICLE) > 0.5


def test_validity_like_womd(scenes):
    share = np.array([s.tracks.valid.mean() for s in scenes])
    assert 0.37 <= np.median(share) <= 0.61
    now_share = np.array([s.tracks.valid[:, 10].mean() for s in scenes])
    assert 0.45 <= np.median(now_share) <= 0.7, "real WOMD: 50-60 % of tracks valid at the current step"
    all_gaps = []
    for scene in scenes:
        valid = scene.tracks.valid
        assert valid.any(axis=1).all(), "every track is valid at least once"
        assert valid[scene.sdc_track_index].all()
        gaps = np.concatenate([np.diff(np.flatnonzero(row)) - 1 for row in valid if row.sum() > 1])
        gaps = gaps[gaps > 0]
        assert 30 <= len(gaps) <= 400, "real WOMD: 110-173 interior gaps per scene"
        all_gaps.append(gaps)
        invalid = ~valid
        for name in ("x", "y", "length", "width", "height", "heading", "vx", "vy"):
            assert not getattr(scene.tracks, name)[invalid].any(), f"{name} is 0 where invalid"
    # Tracks enter and leave at the ends; inside, gaps are short dropouts, mostly one step.
    all_gaps = np.concatenate(all_gaps)
    assert all_gaps.max() <= 5 and np.mean(all_gaps == 1) >= 0.6


def test_many_vehicles_stand_still(scenes):
    speeds = []
    for scene in scenes:
        t = scene.tracks
        now = (t.object_type == ObjectType.VEHICLE) & t.valid[:, 10]
        speeds.append(np.hypot(t.vx[now, 10], t.vy[now, 10]))
    speeds = np.concatenate(speeds)
    assert np.median(speeds) <= 1.5, "real WOMD: vehicle current speed median ~0.5 m/s (many parked)"
    assert 0.25 <= np.mean(speeds < 0.1) <= 0.6


def test_vehicles_going_the_same_way_never_overlap(scenes):
    for scene in scenes:
        t = scene.tracks
        vehicles = np.flatnonzero(t.object_type == ObjectType.VEHICLE)
        for step in range(0, t.num_steps, 3):
            rows = vehicles[t.valid[vehicles, step]]
            xy = np.stack([t.x[rows, step], t.y[rows, step]], axis=1)
            distance = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(len(rows)) * 1e9
            turn = np.abs(np.angle(np.exp(1j * (t.heading[rows, step][:, None] - t.heading[rows, step][None]))))
            assert not ((distance < 1.5) & (turn < 0.2)).any(), f"{scene.scenario_id} step {step}"


def test_sdc_moves_near_the_map_centre(scenes):
    for scene in scenes:
        t, sdc = scene.tracks, scene.sdc_track_index
        assert t.object_type[sdc] == ObjectType.VEHICLE
        path = np.hypot(np.diff(t.x[sdc]), np.diff(t.y[sdc])).sum()
        assert path > 1.0
        points = scene.roadgraph.points.values[:, :2]
        centre = (points.min(axis=0) + points.max(axis=0)) / 2
        assert np.hypot(t.x[sdc, 10] - centre[0], t.y[sdc, 10] - centre[1]) < 80.0


def test_agents_within_range_of_sdc(scenes):
    for scene in scenes:
        t, sdc = scene.tracks, scene.sdc_track_index
        d = np.hypot(t.x - t.x[sdc][None], t.y - t.y[sdc][None])
        assert d[t.valid].max() <= 75.0 + 1e-6


def test_velocity_matches_positions_and_heading(scenes):
    for scene in scenes:
        t = scene.tracks
        both = t.valid[:, 1:] & t.valid[:, :-1]
        fd = np.stack([np.diff(t.x, axis=1), np.diff(t.y, axis=1)], -1) / 0.1
        v = np.stack([t.vx[:, 1:], t.vy[:, 1:]], -1)
        np.testing.assert_allclose(v[both], fd[both], atol=1e-3)
        speed = np.hypot(t.vx, t.vy)
        moving = t.valid & (speed > 3.0) & (t.object_type[:, None] == ObjectType.VEHICLE)
        err = np.angle(np.exp(1j * (np.arctan2(t.vy, t.vx) - t.heading)))[moving]
        assert np.median(np.abs(err)) < 0.1
        assert speed[t.valid].max() < 20.0


def test_map_has_every_kind_and_womd_spacing(scenes):
    kinds = set()
    for scene in scenes:
        g = scene.roadgraph
        assert len(np.unique(g.id)) == g.num_features
        kinds |= set(g.kind.tolist())
        lanes = np.flatnonzero(g.kind == MapFeatureKind.LANE)
        steps = np.concatenate([np.linalg.norm(np.diff(g.points.row(r)[:, :2], axis=0), axis=1) for r in lanes])
        assert 0.45 <= np.median(steps) <= 0.5 and steps.max() < 0.8
        assert abs(g.points.values[:, :2]).max() > 100.0, "a large global offset"
        known = set(g.id.tolist())
        for name in ("entry_lanes", "exit_lanes", "stop_sign_lanes"):
            assert set(getattr(g, name).values.tolist()) <= known
        for name in ("left_neighbors", "right_neighbors", "left_boundaries", "right_boundaries"):
            column = 0 if "neighbors" in name else 2
            assert set(getattr(g, name).values[:, column].tolist()) <= known
    assert set(MapFeatureKind) <= kinds
    types = np.concatenate([s.roadgraph.type[s.roadgraph.kind == MapFeatureKind.LANE] for s in scenes])
    assert LaneType.BIKE_LANE in types
    lines = np.concatenate([s.roadgraph.type[s.roadgraph.kind == MapFeatureKind.ROAD_LINE] for s in scenes])
    assert {RoadLineType.BROKEN_SINGLE_WHITE, RoadLineType.SOLID_DOUBLE_YELLOW, RoadLineType.SOLID_SINGLE_WHITE} <= set(
        lines.tolist()
    )
    edges = np.concatenate([s.roadgraph.type[s.roadgraph.kind == MapFeatureKind.ROAD_EDGE] for s in scenes])
    assert {RoadEdgeType.BOUNDARY, RoadEdgeType.MEDIAN} <= set(edges.tolist())
    # Real WOMD: 200-400 features and 9k-20k points per scene (one fixture: 199 lanes, 59 road
    # lines, 28 road edges).
    count = lambda kind: np.median([(s.roadgraph.kind == kind).sum() for s in scenes])  # noqa: E731
    assert 200 <= np.median([s.roadgraph.num_features for s in scenes]) <= 400
    assert 9000 <= np.median([s.roadgraph.num_points for s in scenes]) <= 20000
    assert (
        count(MapFeatureKind.LANE) >= 120
        and count(MapFeatureKind.ROAD_LINE) >= 35
        and count(MapFeatureKind.ROAD_EDGE) >= 15
    )


def test_map_lies_around_the_sdc(scenes):
    far = []
    for scene in scenes:
        t, sdc = scene.tracks, scene.sdc_track_index
        points = scene.roadgraph.points.values[:, :2]
        far.append(np.hypot(points[:, 0] - t.x[sdc, 10], points[:, 1] - t.y[sdc, 10]).max())
    assert max(far) < 180.0 and np.median(far) < 150.0, "a +-150 m raster holds the map"


def test_signals_control_lanes_and_change(scenes):
    changed = 0
    for scene in scenes:
        sig = scene.signals
        if not len(sig.state):
            continue
        lanes = set(scene.roadgraph.id[scene.roadgraph.kind == MapFeatureKind.LANE].tolist())
        assert set(sig.lane.values.tolist()) <= lanes
        per_step = sig.state.reshape(sig.lane.num_rows, -1)
        changed += bool((per_step != per_step[:1]).any())
    assert changed >= 1


def test_tracks_to_predict_and_objects_of_interest(scenes):
    pairs = 0
    for scene in scenes:
        t = scene.tracks
        ttp = scene.tracks_to_predict
        assert 1 <= len(ttp) <= 8 and len(set(ttp.tolist())) == len(ttp)
        assert t.valid[ttp, 10].all()
        assert (t.valid[ttp, 11:].mean(axis=1) >= 0.8).all()
        assert set(scene.difficulty.tolist()) <= {1, 2}
        ooi = scene.objects_of_interest
        if len(ooi):
            pairs += 1
            assert len(ooi) == 2
            rows = [int(np.flatnonzero(t.id == i)[0]) for i in ooi]
            assert set(rows) <= set(ttp.tolist())
            a, b = [np.stack([t.x[r][t.valid[r]], t.y[r][t.valid[r]]], 1) for r in rows]
            assert np.linalg.norm(a[:, None] - b[None], axis=-1).min() < 5.0
    assert pairs >= 1
