"""RasterConfig and the raster geometry written in kraken/raster/config.py's docstring."""

import dataclasses
import math

import numpy as np
import pytest

from kraken.raster.config import RasterConfig, frame_of, pixel_centers_xy, xy_to_uv
from kraken.scene import SignalState
from tests.helpers import make_scene

CENTER = np.array([1000.0, -2000.0])


def test_defaults_are_the_contract():
    c = RasterConfig()
    assert (c.size, c.resolution, c.rotate_to_sdc, c.shape, c.extent_m) == (400, 0.75, False, (400, 400), 300.0)
    assert c.unavailable_states == (SignalState.STOP, SignalState.ARROW_STOP)
    hash(c)  # frozen and hashable: usable as a cache key / in a config hash
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.size = 10


@pytest.mark.parametrize(
    "field, value",
    [
        ("size", 0),
        ("size", 10.0),
        ("size", True),
        ("resolution", 0.0),
        ("resolution", float("nan")),
        ("lane_width_m", -1.0),
        ("stop_sign_radius_m", float("inf")),
        ("unavailable_states", (42,)),
    ],
)
def test_bad_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        RasterConfig(**{field: value})


@pytest.mark.parametrize("size, res", [(400, 0.75), (7, 2.0)])
def test_pixel_centres_follow_the_documented_formula(size, res):
    c = RasterConfig(size=size, resolution=res)
    rows, cols = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    xy = pixel_centers_xy(rows, cols, CENTER, 0.0, c)
    assert np.allclose(xy[..., 0], CENTER[0] + (cols + 0.5 - size / 2) * res)
    assert np.allclose(xy[..., 1], CENTER[1] + (size / 2 - rows - 0.5) * res)


@pytest.mark.parametrize("angle", [0.0, 0.5, -2.0])
def test_xy_to_uv_inverts_pixel_centres(angle):
    c = RasterConfig()
    rows, cols = np.array([0, 0, 399, 123]), np.array([0, 399, 0, 321])
    uv = xy_to_uv(pixel_centers_xy(rows, cols, CENTER, angle, c), CENTER, angle, c)
    assert np.allclose(uv, np.stack([cols + 0.5, rows + 0.5], -1))


def test_y_is_up_and_x_is_right():
    c = RasterConfig()
    uv = xy_to_uv(CENTER + np.array([[0, 0], [0, 10.0], [10.0, 0]]), CENTER, 0.0, c)
    assert np.allclose(uv[0], [200, 200])
    assert uv[1, 1] < 200 and uv[1, 0] == 200  # north: towards row 0
    assert uv[2, 0] > 200 and uv[2, 1] == 200  # east: towards the last column


def test_rotation_puts_the_heading_along_plus_x():
    c = RasterConfig(rotate_to_sdc=True)
    h = math.radians(30)
    ahead = CENTER + 15 * np.array([math.cos(h), math.sin(h)])
    left = CENTER + 6 * np.array([-math.sin(h), math.cos(h)])
    uv = xy_to_uv(np.stack([ahead, left]), CENTER, h, c)
    assert np.allclose(uv, [[200 + 20, 200], [200, 200 - 8]])


def test_frame_is_the_sdc_at_the_current_step():
    scene = make_scene()
    t, i, now = scene.tracks, scene.sdc_track_index, scene.current_time_index
    center, angle = frame_of(scene, RasterConfig())
    assert center.tolist() == [t.x[i, now], t.y[i, now]] and angle == 0.0
    assert frame_of(scene, RasterConfig(rotate_to_sdc=True))[1] == float(t.heading[i, now])


def test_sdc_not_valid_now_is_a_clear_error():
    scene = make_scene()
    valid = scene.tracks.valid.copy()
    valid[scene.sdc_track_index, scene.current_time_index] = False
    bad = dataclasses.replace(scene, tracks=dataclasses.replace(scene.tracks, valid=valid))
    with pytest.raises(ValueError, match="SDC .* should be valid at the current step"):
        frame_of(bad, RasterConfig())
    with pytest.raises(ValueError, match="sdc_track_index 9"):
        frame_of(dataclasses.replace(scene, sdc_track_index=9), RasterConfig())
