"""The channel table and every encoding's round trip and error bound (kraken/raster/channels.py)."""

import math

import numpy as np
import pytest

from kraken.raster import channels as ch

PAPER_ORDER = (
    "lane",
    "lane_speed_limit",
    "lane_direction",
    "lane_available",
    "crosswalk",
    "speed_bump",
    "road_area",
    "stop_sign",
    "vehicle",
    "pedestrian",
    "cyclist",
    "vehicle_vx",
    "vehicle_vy",
    "pedestrian_vx",
    "pedestrian_vy",
    "cyclist_vx",
    "cyclist_vy",
)


def test_table_is_the_papers_order_and_consistent():
    assert ch.CHANNEL_NAMES == PAPER_ORDER
    assert ch.MAP_CHANNELS + ch.VELOCITY_CHANNELS == PAPER_ORDER
    assert (ch.NUM_MAP_CHANNELS, ch.NUM_VELOCITY_CHANNELS) == (11, 6)
    for i, c in enumerate(ch.CHANNELS):
        assert c.index == i and ch.channel_index(c.name) is c
        assert (c.array, c.dtype) in (("map", "uint8"), ("velocity", "int16"))
        assert c.slot == (i if c.array == "map" else i - 11)
        assert c.encoding in ("binary", "code", "fixed")
        assert (c.scale is not None) == (c.encoding == "fixed")


def test_unknown_channel_name_is_a_clear_error():
    with pytest.raises(ValueError, match="got 'lanes'"):
        ch.channel_index("lanes")


def test_speed_limit_codes_round_trip_within_half_mph():
    mph = np.array([0.0, 0.4, 25.0, 35.6, 45.0, 65.4, 253.0, 300.0, -5.0, np.nan])
    codes = ch.encode_speed_limit(mph, np.zeros(len(mph), bool))
    assert codes.dtype == np.uint8 and codes.min() >= 1 and codes.max() <= 254
    back, vehicle, bike = ch.decode_speed_limit(codes)
    assert vehicle.all() and not bike.any()
    expected = np.clip(np.nan_to_num(mph), 0, ch.SPEED_MAX_MPH)
    assert np.abs(back - expected).max() <= 0.5
    bike_codes = ch.encode_speed_limit(np.array([0.0, 15.0]), np.array([True, True]))
    assert bike_codes.tolist() == [ch.SPEED_BIKE_LANE] * 2
    mph_b, vehicle_b, bike_b = ch.decode_speed_limit(np.array([0, ch.SPEED_BIKE_LANE], np.uint8))
    assert mph_b.tolist() == [0, 0] and not vehicle_b.any() and bike_b.tolist() == [False, True]


def test_every_speed_code_decodes_to_itself():
    codes = np.arange(256, dtype=np.uint8)
    mph, vehicle, bike = ch.decode_speed_limit(codes)
    again = ch.encode_speed_limit(mph[vehicle], bike[vehicle])
    assert np.array_equal(again, codes[vehicle])


def test_direction_error_is_within_0p71_degrees_everywhere():
    angle = np.linspace(-4 * math.pi, 4 * math.pi, 100_001)
    codes = ch.encode_direction(angle)
    assert codes.dtype == np.uint8 and codes.min() == 1 and codes.max() == 255
    back, valid = ch.decode_direction(codes)
    assert valid.all()
    err = np.abs((back - angle + math.pi) % (2 * math.pi) - math.pi)
    assert math.degrees(err.max()) <= 0.5 * 360 / 255 + 1e-4 < 1.5  # float32 decode


def test_every_direction_code_decodes_to_itself():
    codes = np.arange(1, 256, dtype=np.uint8)
    angle, valid = ch.decode_direction(codes)
    assert valid.all() and np.array_equal(ch.encode_direction(angle), codes)
    assert not ch.decode_direction(np.uint8(0))[1]


def test_velocity_reads_back_within_0p1_mps_over_40_mps():
    v = np.linspace(-40, 40, 80_001)
    codes = ch.encode_velocity(v)
    assert codes.dtype == np.int16
    assert np.abs(ch.decode_velocity(codes) - v).max() <= ch.VELOCITY_UNIT_MPS / 2 + 1e-5 < 0.1  # float32 decode


def test_velocity_clips_symmetrically_and_nan_is_zero():
    codes = ch.encode_velocity(np.array([1e6, -1e6, np.nan]))
    assert codes.tolist() == [ch.VELOCITY_MAX_CODE, -ch.VELOCITY_MAX_CODE, 0]


def test_kraken_raster_imports_no_framework(repo_root):
    import subprocess
    import sys

    code = (
        "import sys, kraken.raster; "
        "print(','.join(m for m in ('torch', 'tensorflow', 'apache_beam', 'waymo_open_dataset') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=repo_root, check=True)
    assert done.stdout.strip() == ""
