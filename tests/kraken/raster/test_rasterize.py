"""Scene -> Raster (kraken/raster/rasterize.py): what a user would check on the channels."""

from __future__ import annotations

import dataclasses
import hashlib
import math

import cv2
import numpy as np
import pytest

from kraken.raster import (
    CHANNEL_NAMES,
    RasterConfig,
    decode_direction,
    decode_speed_limit,
    decode_velocity,
    pixel_centers_xy,
    raster_from_scene,
)
from kraken.scene import (
    LaneType,
    MapFeatureKind,
    ObjectType,
    Ragged,
    RoadGraph,
    Scene,
    SignalState,
    Tracks,
    TrafficSignals,
)
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.tfrecord import read_records
from tests.helpers import make_scene

SDC = (1000.0, -2000.0)  # global offsets keep the tests honest about centring
STEPS, NOW = 11, 10


def lane(lane_id, xy, *, lane_type=LaneType.SURFACE_STREET, mph=25.0):
    return dict(id=lane_id, kind=MapFeatureKind.LANE, type=lane_type, xy=xy, mph=mph)


def feature(feature_id, kind, xy):
    return dict(id=feature_id, kind=kind, type=0, xy=xy, mph=0.0)


def agent(object_type, x, y, heading=0.0, length=4.0, width=2.0, vx=0.0, vy=0.0, valid=True):
    return dict(type=object_type, x=x, y=y, heading=heading, length=length, width=width, vx=vx, vy=vy, valid=valid)


def straight(x0, y0, x1, y1, step=0.5):
    """Points from (x0, y0) to (x1, y1), `step` metres apart (relative to the SDC)."""
    n = max(2, int(round(math.hypot(x1 - x0, y1 - y0) / step)) + 1)
    t = np.linspace(0, 1, n)[:, None]
    return np.array([x0, y0]) + t * (np.array([x1, y1]) - np.array([x0, y0]))


def build_scene(features=(), agents=(), signals=None, sdc_heading=0.0, sdc_size=(4.0, 2.0)) -> Scene:
    """A scene with the SDC (a vehicle, track 0) at SDC; coordinates are relative to it.

    Args:
      features: dicts from `lane` / `feature`, xy relative to the SDC.
      agents: dicts from `agent`, positions relative to the SDC; constant over the steps.
      signals: {lane id: SignalState} at every step, or None.
      sdc_heading: the SDC's heading, radians.
      sdc_size: the SDC's (length, width).
    """
    rows = [agent(ObjectType.VEHICLE, 0.0, 0.0, sdc_heading, *sdc_size)] + list(agents)
    n = len(rows)

    def col(key, dtype):
        return np.repeat(np.array([r[key] for r in rows], dtype)[:, None], STEPS, 1)

    valid = np.ones((n, STEPS), bool)
    valid[:, NOW] = [r["valid"] for r in rows]
    tracks = Tracks(
        id=np.arange(n, dtype=np.int32),
        object_type=np.array([r["type"] for r in rows], np.int8),
        x=col("x", np.float64) + SDC[0],
        y=col("y", np.float64) + SDC[1],
        z=np.zeros((n, STEPS)),
        length=col("length", np.float32),
        width=col("width", np.float32),
        height=np.ones((n, STEPS), np.float32),
        heading=col("heading", np.float32),
        vx=col("vx", np.float32),
        vy=col("vy", np.float32),
        valid=valid,
    )
    f = len(features)
    pts = [np.column_stack([np.asarray(r["xy"], float).reshape(-1, 2) + SDC, np.zeros(len(r["xy"]))]) for r in features]

    def empty(width=None):
        return Ragged.from_rows([[]] * f, np.int64, () if width is None else (width,))

    roadgraph = RoadGraph(
        id=np.array([r["id"] for r in features], np.int64),
        kind=np.array([r["kind"] for r in features], np.int8),
        type=np.array([r["type"] for r in features], np.int8),
        points=Ragged.from_rows(pts, np.float64, (3,)),
        speed_limit_mph=np.array([r["mph"] for r in features], np.float64),
        interpolating=np.zeros(f, bool),
        entry_lanes=empty(),
        exit_lanes=empty(),
        stop_sign_lanes=empty(),
        left_neighbors=empty(5),
        right_neighbors=empty(5),
        left_boundaries=empty(4),
        right_boundaries=empty(4),
    )
    signals = signals or {}
    ids, states = list(signals), [int(s) for s in signals.values()]
    traffic = TrafficSignals(
        lane=Ragged.from_rows([ids] * STEPS, np.int64),
        state=np.array(states * STEPS, np.int8),
        stop_point=np.zeros((len(ids) * STEPS, 3)),
    )
    scene = Scene(
        scenario_id="raster-test",
        timestamps=np.arange(STEPS) * 0.1,
        current_time_index=NOW,
        sdc_track_index=0,
        tracks=tracks,
        roadgraph=roadgraph,
        signals=traffic,
        tracks_to_predict=np.zeros(0, np.int32),
        difficulty=np.zeros(0, np.int8),
        objects_of_interest=np.zeros(0, np.int32),
    )
    scene.validate()
    return scene


def pixels(plane) -> set:
    return set(zip(*map(np.ndarray.tolist, np.nonzero(plane))))


@pytest.fixture(scope="module")
def real_scene(womd_fixture_path):
    return scene_from_scenario_bytes(next(iter(read_records(str(womd_fixture_path)))).data)


# --- shape, dtype, determinism --------------------------------------------------------------


@pytest.mark.parametrize("rotate", [False, True])
def test_arrays_have_the_contract_dtypes_and_shapes(rotate):
    r = raster_from_scene(make_scene(), RasterConfig(rotate_to_sdc=rotate))
    assert r.map.dtype == np.uint8 and r.map.shape == (11, 400, 400)
    assert r.velocity.dtype == np.int16 and r.velocity.shape == (6, 400, 400)
    assert [r.channel(n).shape for n in CHANNEL_NAMES] == [(400, 400)] * 17
    assert r.center.dtype == np.float64 and r.center.tolist() == [1010.0, -2000.0]  # 1 s at 10 m/s
    for name in (
        "lane",
        "lane_available",
        "crosswalk",
        "speed_bump",
        "road_area",
        "stop_sign",
        "vehicle",
        "pedestrian",
        "cyclist",
    ):
        assert set(np.unique(r.channel(name)).tolist()) <= {0, 1}, name


def test_same_scene_same_bytes():
    scene = make_scene()
    a, b = raster_from_scene(scene), raster_from_scene(scene)
    assert a.map.tobytes() == b.map.tobytes() and a.velocity.tobytes() == b.velocity.tobytes()


def test_helper_scene_has_every_channel():
    r = raster_from_scene(make_scene())
    empty = [n for n in CHANNEL_NAMES if not r.channel(n).any() and not n.endswith("_vy") and n != "pedestrian_vx"]
    assert empty == []  # the pedestrian walks north (vx = 0) and the vehicle east (vy = 0)


# --- lanes ----------------------------------------------------------------------------------


@pytest.mark.parametrize("res", [0.75, 0.5])
def test_a_lane_at_known_coordinates_lands_on_the_expected_pixels(res):
    config = RasterConfig(resolution=res)
    r = raster_from_scene(build_scene([lane(1, straight(-10, 0.3, 10, 0.3))]), config)
    row = math.floor(200 - 0.3 / res)
    cols = range(math.floor(200 - 10 / res), math.floor(200 + 10 / res) + 1)
    assert pixels(r.channel("lane")) == {(row, c) for c in cols}
    # every lane pixel's centre is within half a pixel of the lane (rows) and on its span
    xy = pixel_centers_xy(np.array([row]), np.array([cols[0]]), r.center, 0.0, config)[0] - SDC
    assert abs(xy[1] - 0.3) <= res / 2 and abs(xy[0] + 10) <= res / 2


def test_sparse_lane_points_are_joined_without_gaps():
    # 9 m between points, 12 pixels: densified along the segment, 8-connected.
    r = raster_from_scene(build_scene([lane(1, straight(-40, -30, 40, 25, step=9.0))]))
    plane = r.channel("lane")
    assert cv2.connectedComponents(plane, connectivity=8)[0] == 2  # background + one line
    assert plane.sum() >= max(80, 55) / 0.75


@pytest.mark.parametrize("rotate", [False, True])
@pytest.mark.parametrize("deg", [0, 1, 44, 90, 135.5, 180, 200, 270, 359.4])
def test_direction_reads_back_within_1p5_degrees(deg, rotate):
    a, h = math.radians(deg), math.radians(37) if rotate else 0.0
    xy = straight(5 * math.cos(a), 5 * math.sin(a), 60 * math.cos(a), 60 * math.sin(a))
    r = raster_from_scene(build_scene([lane(1, xy)], sdc_heading=h), RasterConfig(rotate_to_sdc=rotate))
    plane = r.channel("lane_direction")
    assert np.array_equal(plane > 0, r.channel("lane") > 0)
    angle, _ = decode_direction(plane[plane > 0])
    err = np.abs((angle - (a - h) + math.pi) % (2 * math.pi) - math.pi)
    assert len(angle) > 50 and math.degrees(err.max()) <= 0.71


def test_speed_limits_read_back_and_bike_lanes_are_distinct():
    mphs = [0.0, 25.0, 35.4, 45.0, 65.0]
    features = [lane(i, straight(-30, 10 * i - 20, 30, 10 * i - 20), mph=m) for i, m in enumerate(mphs)]
    features.append(lane(9, straight(-30, 35, 30, 35), lane_type=LaneType.BIKE_LANE, mph=0.0))
    r = raster_from_scene(build_scene(features))
    mph, vehicle, bike = decode_speed_limit(r.channel("lane_speed_limit"))
    assert np.array_equal(vehicle | bike, r.channel("lane") > 0)
    for i, m in enumerate(mphs):
        row = math.floor(200 - (10 * i - 20) / 0.75)
        values = mph[row][vehicle[row]]
        assert len(values) > 70 and np.abs(values - m).max() <= 0.5
    assert bike[math.floor(200 - 35 / 0.75)].sum() > 70 and bike.sum() == bike[math.floor(200 - 35 / 0.75)].sum()


def test_overlapping_lanes_keep_the_later_feature():
    xy = straight(-20, 0, 20, 0)
    r = raster_from_scene(build_scene([lane(1, xy, mph=25), lane(2, xy, mph=45)]))
    mph, vehicle, _ = decode_speed_limit(r.channel("lane_speed_limit"))
    assert vehicle.sum() > 50 and set(mph[vehicle].tolist()) == {45}


# --- availability ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "state, available",
    [
        (None, True),
        (SignalState.UNKNOWN, True),
        (SignalState.GO, True),
        (SignalState.ARROW_GO, True),
        (SignalState.CAUTION, True),
        (SignalState.ARROW_CAUTION, True),
        (SignalState.FLASHING_CAUTION, True),
        (SignalState.FLASHING_STOP, True),
        (SignalState.STOP, False),
        (SignalState.ARROW_STOP, False),
    ],
)
def test_availability_follows_the_current_light(state, available):
    controlled, free = lane(1, straight(-20, 5, 20, 5)), lane(2, straight(-20, -5, 20, -5))
    r = raster_from_scene(build_scene([controlled, free], signals=None if state is None else {1: state}))
    on = r.channel("lane") > 0
    avail = r.channel("lane_available")
    row1, row2 = math.floor(200 - 5 / 0.75), math.floor(200 + 5 / 0.75)
    assert (avail[row1][on[row1]] == (1 if available else 0)).all() and on[row1].sum() > 50
    assert (avail[row2][on[row2]] == 1).all()  # the lane without a signal stays available
    assert not (avail > 0)[~on].any()


def test_helper_scene_light_turns_red_at_step_40():
    scene = make_scene()  # lane 100 is GO before step 40, STOP from step 40
    before = raster_from_scene(scene)
    after = raster_from_scene(dataclasses.replace(scene, current_time_index=45))
    lane_100 = before.channel("lane_speed_limit") == 26  # 25 mph; lane 101 is a bike lane
    assert lane_100.sum() > 20
    assert (before.channel("lane_available")[lane_100] == 1).all()
    assert (after.channel("lane_available")[lane_100] == 0).all()
    # Lane 101 (no signal) stays available, but for the pixel it shares with lane 100's end:
    # there the unavailable lane wins.
    bike = after.channel("lane_available")[after.channel("lane_speed_limit") == 255]
    assert len(bike) > 10 and (bike == 0).sum() <= 1


def test_a_red_lane_crossing_a_green_one_makes_the_crossing_unavailable():
    green, red = lane(1, straight(-20, 0.1, 20, 0.1)), lane(2, straight(0.1, -20, 0.1, 20))
    r = raster_from_scene(build_scene([green, red], signals={1: SignalState.GO, 2: SignalState.STOP}))
    avail = r.channel("lane_available")
    assert avail[199, 200] == 0 and avail[199, 180] == 1 and avail[180, 200] == 0


# --- polygons, stop signs, road area --------------------------------------------------------


def test_crosswalk_and_speed_bump_outlines_and_road_area():
    cw = np.array([[10, 10], [16, 10], [16, 13], [10, 13]], float)
    bump = np.array([[-10, -10], [-4, -10], [-4, -9], [-10, -9]], float)
    drive = np.array([[30, 30], [40, 30], [40, 40], [30, 40]], float)
    r = raster_from_scene(
        build_scene(
            [
                feature(1, MapFeatureKind.CROSSWALK, cw),
                feature(2, MapFeatureKind.SPEED_BUMP, bump),
                feature(3, MapFeatureKind.DRIVEWAY, drive),
                lane(4, straight(-50, -30, 50, -30)),
            ]
        )
    )
    outline = r.channel("crosswalk")
    r0, r1 = math.floor(200 - 13 / 0.75 + 0.5), math.floor(200 - 10 / 0.75 + 0.5)
    assert outline[r0 : r1 + 1].any() and outline[(r0 + r1) // 2, 200 + 17] == 0  # outline, not filled
    assert abs(int(outline.sum()) - 2 * (6 + 3) / 0.75) <= 6
    assert r.channel("speed_bump").sum() >= 2 * 6 / 0.75
    road = r.channel("road_area") > 0
    assert road[200 - 35 * 4 // 3, 200 + 35 * 4 // 3]  # inside the driveway
    assert road[outline > 0].all() and road[r.channel("speed_bump") > 0].all()
    # The lane is drawn at lane width (3.6 m ~ 5 px) into the road area.
    lane_row = math.floor(200 + 30 / 0.75)
    column = road[:, 200]
    assert column[lane_row] and 4 <= column[lane_row - 6 : lane_row + 7].sum() <= 6
    assert road[r.channel("lane") > 0].all()


def test_stop_sign_is_a_disk_of_the_configured_radius():
    r = raster_from_scene(build_scene([feature(1, MapFeatureKind.STOP_SIGN, [[3.0 * 0.75 + 0.375, 0.375]])]))
    plane = r.channel("stop_sign")
    assert plane.sum() == 13 and plane[199, 203] == 1  # radius 1.5 m = 2 px around pixel (199, 203)


# --- agents ---------------------------------------------------------------------------------


@pytest.mark.parametrize("rotate", [False, True])
@pytest.mark.parametrize("deg", [0, 30, 90, 151])
def test_agent_box_covers_the_expected_pixels(deg, rotate):
    config = RasterConfig(resolution=0.25, rotate_to_sdc=rotate)
    h, sdc_h = math.radians(deg), math.radians(20) if rotate else 0.0
    bus = agent(ObjectType.VEHICLE, 20.0, -12.0, h, 12.0, 2.5)
    r = raster_from_scene(build_scene(agents=[bus], sdc_heading=sdc_h, sdc_size=(1.0, 1.0)), config)
    plane = r.channel("vehicle").copy()
    plane[196:204, 196:204] = 0  # the SDC, at the centre
    assert abs(plane.sum() - 12 * 2.5 / 0.25**2) <= 0.05 * 12 * 2.5 / 0.25**2
    rows, cols = np.nonzero(plane)
    local = pixel_centers_xy(rows, cols, r.center, r.angle, config) - (np.array(SDC) + [20, -12])
    along = local @ [math.cos(h), math.sin(h)]
    across = local @ [-math.sin(h), math.cos(h)]
    assert np.abs(along).max() <= 6 + 1e-9 and np.abs(across).max() <= 1.25 + 1e-9
    assert np.abs(along).max() > 5.7 and np.abs(across).max() > 1.0  # and it fills the box


@pytest.mark.parametrize(
    "object_type, name",
    [
        (ObjectType.VEHICLE, "vehicle"),
        (ObjectType.PEDESTRIAN, "pedestrian"),
        (ObjectType.CYCLIST, "cyclist"),
    ],
)
@pytest.mark.parametrize("vx, vy", [(-40.0, 40.0), (39.996, -0.004), (12.345, -7.777), (0.0, 0.05)])
def test_velocity_reads_back_within_0p1_mps(object_type, name, vx, vy):
    a = agent(object_type, -30.0, 20.0, 0.4, 3.0, 3.0, vx=vx, vy=vy)
    r = raster_from_scene(build_scene(agents=[a]))
    occupied = r.channel(name) > 0
    if name == "vehicle":
        occupied[190:210, 190:210] = False  # not the SDC
    assert occupied.sum() >= 12
    got_x = decode_velocity(r.channel(f"{name}_vx")[occupied])
    got_y = decode_velocity(r.channel(f"{name}_vy")[occupied])
    assert np.abs(got_x - vx).max() <= 0.006 and np.abs(got_y - vy).max() <= 0.006
    for other in ("vehicle", "pedestrian", "cyclist"):
        if other != name and other != "vehicle":
            assert not r.channel(other).any() and not r.channel(f"{other}_vx").any()


def test_velocity_is_rotated_with_the_raster():
    h = math.radians(30)
    a = agent(ObjectType.CYCLIST, 10.0, 10.0, h, 2.0, 1.0, vx=5 * math.cos(h), vy=5 * math.sin(h))
    r = raster_from_scene(build_scene(agents=[a], sdc_heading=h), RasterConfig(rotate_to_sdc=True))
    on = r.channel("cyclist") > 0
    assert on.any()
    assert np.allclose(decode_velocity(r.channel("cyclist_vx")[on]), 5.0, atol=0.01)
    assert np.allclose(decode_velocity(r.channel("cyclist_vy")[on]), 0.0, atol=0.01)


def test_agents_invalid_now_or_of_other_types_are_not_drawn():
    agents = [
        agent(ObjectType.PEDESTRIAN, 10, 10, valid=False),
        agent(ObjectType.OTHER, -10, 10),
        agent(ObjectType.UNSET, 10, -10),
    ]
    r = raster_from_scene(build_scene(agents=agents))
    assert not r.channel("pedestrian").any() and r.map[8:].sum() == r.channel("vehicle").sum() > 0
    assert r.channel("vehicle")[:, :190].sum() == 0  # only the SDC


# --- rotation, clipping, empty scenes -------------------------------------------------------


def test_rotate_to_sdc_makes_a_lane_along_the_heading_horizontal():
    h = math.radians(33)
    along = straight(
        -40 * math.cos(h) - 3.2 * math.sin(h),
        -40 * math.sin(h) + 3.2 * math.cos(h),
        40 * math.cos(h) - 3.2 * math.sin(h),
        40 * math.sin(h) + 3.2 * math.cos(h),
    )  # 3.2 m to the left
    scene = build_scene([lane(1, along)], sdc_heading=h)
    rotated = raster_from_scene(scene, RasterConfig(rotate_to_sdc=True))
    rows, cols = np.nonzero(rotated.channel("lane"))
    assert set(rows.tolist()) == {math.floor(200 - 3.2 / 0.75)} and cols.max() - cols.min() >= 100
    assert set(rotated.channel("lane_direction")[rows, cols].tolist()) == {1}  # angle 0
    assert rotated.angle == pytest.approx(h)
    unrotated_rows = np.nonzero(raster_from_scene(scene).channel("lane"))[0]
    assert unrotated_rows.max() - unrotated_rows.min() > 50


def test_features_partly_or_wholly_outside_are_clipped_without_error():
    far = 1.0e6
    features = [
        lane(1, np.array([[-500.0, 0.2], [500.0, 0.2]])),  # two points, far outside on both sides
        lane(2, straight(far, far, far + 20, far)),  # wholly outside
        feature(3, MapFeatureKind.CROSSWALK, np.array([[140, -5], [160, -5], [160, 5], [140, 5]], float)),
        feature(4, MapFeatureKind.CROSSWALK, np.array([[far, far], [far + 3, far], [far, far + 3]])),
        feature(5, MapFeatureKind.STOP_SIGN, [[149.9, 149.9]]),
        feature(6, MapFeatureKind.STOP_SIGN, [[far, 0]]),
        feature(7, MapFeatureKind.DRIVEWAY, np.array([[-1e7, -1e7], [1e7, -1e7], [1e7, -149], [-1e7, -149]])),
    ]
    agents = [agent(ObjectType.VEHICLE, 150.0, 0.0, 0.0, 10.0, 2.0), agent(ObjectType.CYCLIST, far, 0.0)]
    r = raster_from_scene(build_scene(features, agents))
    assert pixels(r.channel("lane")) == {(199, c) for c in range(400)}
    cw = r.channel("crosswalk")
    assert cw[:, 386:].any() and not cw[:, :380].any()  # the part inside only
    assert r.channel("stop_sign")[0, 399] == 1 and r.channel("stop_sign").sum() < 13
    assert r.channel("road_area")[399].all() and not r.channel("road_area")[350, 10]
    vehicle = r.channel("vehicle")
    # 145..155 m by -1..1 m: columns 393-399 (centres from 145.1 m), rows 199-200.
    assert vehicle[:, 393:].sum() == 7 * 2 and vehicle[199:201, 393:].all() and not r.channel("cyclist").any()


def test_empty_map_and_all_agents_outside():
    agents = [agent(ObjectType.PEDESTRIAN, 400.0, 0.0), agent(ObjectType.VEHICLE, -152.1, 3.0)]  # ends at -150.1
    r = raster_from_scene(build_scene([], agents))
    assert not r.map[:8].any()
    assert r.map[8:].sum() == r.channel("vehicle").sum() == r.channel("vehicle")[197:203, 196:204].sum() > 0
    assert not r.velocity.any()  # the SDC stands still


# --- the real fixture -----------------------------------------------------------------------


def test_real_fixture_statistics_are_plausible(real_scene):
    r = raster_from_scene(real_scene)
    nonzero = np.count_nonzero(np.concatenate([r.map, r.velocity != 0])) / (17 * 400 * 400)
    assert 0.01 <= nonzero <= 0.03  # ~2 %, as DESIGN.md measured
    road = r.channel("road_area") > 0
    assert road[r.channel("lane") > 0].all()
    vehicles = r.channel("vehicle") > 0
    assert vehicles.sum() > 400 and (vehicles & road).sum() / vehicles.sum() > 0.6  # parked cars are off lanes
    assert r.channel("vehicle")[199:201, 199:201].all()  # the SDC at the centre
    assert (r.channel("lane_available") == 0)[r.channel("lane") > 0].sum() > 50  # red lights now
    for name in ("crosswalk", "speed_bump", "stop_sign", "pedestrian", "cyclist"):
        assert r.channel(name).any(), name
    speed, vehicle, _ = decode_speed_limit(r.channel("lane_speed_limit"))
    assert set(np.unique(speed[vehicle]).tolist()) <= {0, 10, 15, 40, 45}


# Pinned raster digests: the same bytes in both environments (numpy 1.23 + cv2 4.11 and numpy 2
# + cv2 5.1). A deliberate change to the raster updates these (and the raster spec version).
PINNED_HELPER = "9cd59b4485495c7d"
PINNED_REAL = ["a938d7814099c382", "32661d0c3669c65b"]  # global axes, rotate_to_sdc


def _digest(r) -> str:
    return hashlib.sha256(r.map.tobytes() + r.velocity.tobytes()).hexdigest()[:16]


def test_helper_scene_raster_bytes_are_pinned():
    assert _digest(raster_from_scene(make_scene())) == PINNED_HELPER


def test_real_fixture_raster_bytes_are_pinned(real_scene):
    got = [_digest(raster_from_scene(real_scene, RasterConfig(rotate_to_sdc=rot))) for rot in (False, True)]
    assert got == PINNED_REAL
