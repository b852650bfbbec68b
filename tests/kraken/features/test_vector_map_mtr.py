"""The stored vector map against MTR's preprocessing (sshaoshuai/MTR data_preprocess.py, run
unmodified, from KRAKEN_MTR_REFERENCE (tests/conftest.py), as an oracle): its polylines rebuilt from our sample."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from kraken.format.vector_map import POINT_UNIT
from kraken.scene import LaneType, MapFeatureKind, RoadEdgeType, RoadGraph, RoadLineType, SignalState
from tests.kraken.features.test_vector_map import CASES, ROUNDING_M, parse_proto, scenario_bytes, stored_sample

pytestmark = pytest.mark.etl

# MTR's polyline type (waymo_types.polyline_type) of each (kind, type) of a map feature. Its
# "unknown" sub-types are -1; it has no type for driveways and refuses a map that has one.
MTR_POLYLINE_TYPE = {
    (MapFeatureKind.LANE, LaneType.UNDEFINED): -1,
    (MapFeatureKind.LANE, LaneType.FREEWAY): 1,
    (MapFeatureKind.LANE, LaneType.SURFACE_STREET): 2,
    (MapFeatureKind.LANE, LaneType.BIKE_LANE): 3,
    (MapFeatureKind.ROAD_LINE, RoadLineType.UNKNOWN): -1,
    (MapFeatureKind.ROAD_LINE, RoadLineType.BROKEN_SINGLE_WHITE): 6,
    (MapFeatureKind.ROAD_LINE, RoadLineType.SOLID_SINGLE_WHITE): 7,
    (MapFeatureKind.ROAD_LINE, RoadLineType.SOLID_DOUBLE_WHITE): 8,
    (MapFeatureKind.ROAD_LINE, RoadLineType.BROKEN_SINGLE_YELLOW): 9,
    (MapFeatureKind.ROAD_LINE, RoadLineType.BROKEN_DOUBLE_YELLOW): 10,
    (MapFeatureKind.ROAD_LINE, RoadLineType.SOLID_SINGLE_YELLOW): 11,
    (MapFeatureKind.ROAD_LINE, RoadLineType.SOLID_DOUBLE_YELLOW): 12,
    (MapFeatureKind.ROAD_LINE, RoadLineType.PASSING_DOUBLE_YELLOW): 13,
    (MapFeatureKind.ROAD_EDGE, RoadEdgeType.UNKNOWN): -1,
    (MapFeatureKind.ROAD_EDGE, RoadEdgeType.BOUNDARY): 15,
    (MapFeatureKind.ROAD_EDGE, RoadEdgeType.MEDIAN): 16,
    (MapFeatureKind.STOP_SIGN, 0): 17,
    (MapFeatureKind.CROSSWALK, 0): 18,
    (MapFeatureKind.SPEED_BUMP, 0): 19,
}
# Our unit vector from a point to the previous one differs from MTR's (made from the proto's
# exact points) by at most 2 |error of the difference| / segment length; each coordinate of
# the difference of two points rounded to POINT_UNIT is off by up to one unit.
DIRECTION_ERROR_M = 2 * np.sqrt(3) * POINT_UNIT
FLOAT32_SLACK = 1e-6  # MTR stores all_polylines as float32


def mtr_polylines_from_roadgraph(roadgraph: RoadGraph, origin) -> np.ndarray:
    """MTR's map_infos["all_polylines"] of a scene-frame vector map.

    Args:
      roadgraph: a sample's roadgraph (scene frame).
      origin: the sample's meta["origin"].

    Returns:
      float32 (P, 7): x, y, z (global frame), dir_x, dir_y, dir_z, MTR polyline type per point,
      features in map order, driveways left out. The direction is MTR's: the unit vector from
      the feature's previous point, 0 at its first point (so 0 for a stop sign).
    """
    points = roadgraph.points
    xyz = points.values + np.array([origin[0], origin[1], 0.0])
    first = np.zeros(len(xyz), bool)
    first[points.offsets[:-1][points.lengths > 0]] = True
    previous = np.roll(xyz, 1, axis=0)
    previous[first] = xyz[first]
    step = xyz - previous
    direction = step / np.clip(np.linalg.norm(step, axis=1, keepdims=True), 1e-6, None)
    keep = roadgraph.kind != MapFeatureKind.DRIVEWAY
    types = np.array(
        [
            MTR_POLYLINE_TYPE[(k, t)] if ok else 0
            for k, t, ok in zip(roadgraph.kind.tolist(), roadgraph.type.tolist(), keep)
        ],
        np.float64,
    )
    out = np.concatenate([xyz, direction, np.repeat(types, points.lengths)[:, None]], axis=1)
    return out[np.repeat(keep, points.lengths)].astype(np.float32)


@pytest.fixture(scope="module")
def mtr(mtr_reference_path):
    """MTR's data_preprocess module, unmodified (its folder on sys.path while it imports, for
    its `from waymo_types import ...`)."""
    path = mtr_reference_path / "data_preprocess.py"
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(mtr_reference_path))
        spec = importlib.util.spec_from_file_location("mtr_data_preprocess", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return module


def without_driveways(proto):
    """A copy of the Scenario proto without its driveways (MTR refuses them)."""
    copy = type(proto)()
    copy.CopyFrom(proto)
    del copy.map_features[:]
    copy.map_features.extend(f for f in proto.map_features if f.WhichOneof("feature_data") != "driveway")
    return copy


def test_the_type_table_is_mtrs(mtr):
    """Each entry, by MTR's own names: waymo_types' sub-type names, then polyline_type."""
    names = {
        MapFeatureKind.LANE: mtr.lane_type,
        MapFeatureKind.ROAD_LINE: mtr.road_line_type,
        MapFeatureKind.ROAD_EDGE: mtr.road_edge_type,
    }
    single = {
        MapFeatureKind.STOP_SIGN: "TYPE_STOP_SIGN",
        MapFeatureKind.CROSSWALK: "TYPE_CROSSWALK",
        MapFeatureKind.SPEED_BUMP: "TYPE_SPEED_BUMP",
    }
    want = {(kind, code): mtr.polyline_type[name] for kind, table in names.items() for code, name in table.items()}
    want.update({(kind, 0): mtr.polyline_type[name] for kind, name in single.items()})
    assert want == MTR_POLYLINE_TYPE


@pytest.mark.parametrize("case", CASES)
def test_our_polylines_are_mtrs(case, request, mtr):
    data = scenario_bytes(case, request)
    proto = parse_proto(data)
    sample = stored_sample(data, "scenario")
    has_driveway = any(f.WhichOneof("feature_data") == "driveway" for f in proto.map_features)
    if has_driveway:
        with pytest.raises(ValueError):
            mtr.decode_map_features_from_proto(proto.map_features)
    theirs = mtr.decode_map_features_from_proto(without_driveways(proto).map_features)
    want = theirs["all_polylines"]
    got = mtr_polylines_from_roadgraph(sample.roadgraph, sample.meta["origin"])
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_array_equal(got[:, 6], want[:, 6], err_msg="polyline type")
    position = np.abs(got[:, :3].astype(np.float64) - want[:, :3]).max(axis=1)
    # float32 positions: half a float32 step at the coordinate on top of the rounding.
    assert (position <= ROUNDING_M + np.spacing(np.abs(want[:, :3]).max(axis=1))).all(), (
        f"point {position.argmax()} is {position.max() * 100:.2f} cm off MTR's"
    )
    segment = np.linalg.norm(want[:, :3].astype(np.float64) - np.roll(want[:, :3], 1, axis=0), axis=1)
    bound = DIRECTION_ERROR_M / np.maximum(segment, 1e-9) + FLOAT32_SLACK
    direction = np.linalg.norm(got[:, 3:6] - want[:, 3:6], axis=1)
    assert (direction <= bound).all(), f"point {np.argmax(direction - bound)}: direction off by {direction.max():.3g}"
    # Each feature's point range, kind by kind in map order.
    ranges = np.cumsum(
        np.r_[
            0,
            [
                len(sample.roadgraph.points.row(i))
                for i in range(sample.roadgraph.num_features)
                if sample.roadgraph.kind[i] != MapFeatureKind.DRIVEWAY
            ],
        ]
    )
    ours = [(int(i), k) for i, k in zip(sample.roadgraph.id, sample.roadgraph.kind) if k != MapFeatureKind.DRIVEWAY]
    for name in ("lane", "road_line", "road_edge", "stop_sign", "crosswalk", "speed_bump"):
        rows = [r for r, (_, k) in enumerate(ours) if k == MapFeatureKind[name.upper()]]
        assert [(ours[r][0], (ranges[r], ranges[r + 1])) for r in rows] == [
            (info["id"], info["polyline_index"]) for info in theirs[name]
        ], name


@pytest.mark.parametrize("case", CASES)
def test_our_history_signals_are_mtrs(case, request, mtr):
    data = scenario_bytes(case, request)
    proto = parse_proto(data)
    sample = stored_sample(data, "scenario")
    theirs = mtr.decode_dynamic_map_states_from_proto(proto.dynamic_map_states)
    signals = sample.signals
    first = proto.current_time_index - signals.num_steps + 1
    for k in range(signals.num_steps):
        rows = slice(signals.lane.offsets[k], signals.lane.offsets[k + 1])
        lanes, states = theirs["lane_id"][first + k], theirs["state"][first + k]
        stops = np.asarray(theirs["stop_point"][first + k], np.float64).reshape(-1, 3)
        assert signals.lane.values[rows].tolist() == lanes.reshape(-1).tolist()
        assert [f"LANE_STATE_{SignalState(s).name}" for s in signals.state[rows]] == states.reshape(-1).tolist()
        ours = signals.stop_point[rows] + np.array([*sample.meta["origin"], 0.0])
        assert np.abs(ours - stops).max(initial=0.0) <= ROUNDING_M
