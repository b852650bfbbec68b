"""kraken.geometry: wrap range and turns, frame round trips, and the same bits as the formulas it replaced."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kraken.geometry import cos_sin, from_frame, rotate, to_frame, wrap_angle


@pytest.fixture
def rng():
    return np.random.default_rng(15)


def _angles(rng, dtype=np.float64):
    edges = [k * np.pi for k in range(-6, 7)] + [np.nextafter(np.pi, 0), np.nextafter(-np.pi, 0), 0.0, -0.0, 1e-300]
    return np.concatenate([rng.uniform(-50, 50, 5000), rng.normal(0, 1e4, 500), edges]).astype(dtype)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_wrap_angle_lies_in_the_half_open_turn_and_keeps_the_direction(rng, dtype):
    angles = _angles(rng, dtype)
    wrapped = wrap_angle(angles)
    assert wrapped.dtype == dtype
    pi = dtype(np.pi)
    assert (wrapped >= -pi).all() and (wrapped < pi).all()
    # The same direction: a whole number of turns away (to the rounding of the big inputs).
    a, w = angles.astype(np.float64), wrapped.astype(np.float64)
    off = np.abs((a - w) - 2 * np.pi * np.round((a - w) / (2 * np.pi)))
    assert (off <= 4 * np.finfo(dtype).eps * (np.abs(a) + 4)).all()
    # Angles well inside are kept (to rounding); pi goes to -pi, and so may the float just below
    # it, as (a + pi) rounds up to 2 pi.
    inside = angles[(np.abs(angles) < pi - 1e-5) & (np.abs(angles) > 1e-3)]
    np.testing.assert_allclose(wrap_angle(inside), inside, rtol=0, atol=4 * np.finfo(dtype).eps)
    assert wrap_angle(np.array([np.pi], dtype))[0] == -pi


def test_wrap_angle_of_a_python_float_is_the_math_formula_to_the_bit(rng):
    for a in _angles(rng)[:500].tolist():
        got = wrap_angle(a)
        assert type(got) is float
        assert got == (a + math.pi) % (2 * math.pi) - math.pi
        assert got == float(wrap_angle(np.array([a]))[0])  # scalar and array agree


def test_wrap_angle_float32_agrees_with_the_official_ops_fmod_wrap(rng):
    # kraken.metrics.motion wraps a float32 heading change as the op does; this is the same bits.
    diff = rng.uniform(-4 * np.pi, 4 * np.pi, 20000).astype(np.float32)
    two_pi, pi = np.float32(2 * np.pi), np.float32(np.pi)
    op = np.fmod(diff + pi, two_pi)
    op = np.where(op < 0, op + two_pi, op) - pi
    np.testing.assert_array_equal(wrap_angle(diff), op)


def test_wrap_angle_is_not_arctan2_of_sin_and_cos(rng):
    # The two differ in the last bits (and at pi): code that used one must keep it.
    angles = rng.uniform(-20, 20, 5000)
    assert (wrap_angle(angles) != np.arctan2(np.sin(angles), np.cos(angles))).any()


def test_cos_sin_takes_math_for_scalars_and_numpy_for_arrays(rng):
    a = rng.uniform(-10, 10, 200)
    for x in a.tolist():
        assert cos_sin(x) == (math.cos(x), math.sin(x))
        assert cos_sin(np.float64(x)) == (math.cos(x), math.sin(x))
    c, s = cos_sin(a)
    np.testing.assert_array_equal(c, np.cos(a))
    np.testing.assert_array_equal(s, np.sin(a))


def test_frames_round_trip_and_put_the_origin_at_zero(rng):
    xy = rng.uniform(-500, 500, (7, 30, 2))
    origin = rng.uniform(-9000, 9000, (7, 1, 2))
    heading = rng.uniform(-np.pi, np.pi, (7, 1))
    local = to_frame(xy, origin, heading)
    np.testing.assert_allclose(from_frame(local, origin, heading), xy, rtol=0, atol=1e-9)
    np.testing.assert_allclose(to_frame(from_frame(xy, origin, heading), origin, heading), xy, rtol=0, atol=1e-9)
    # Distances are kept; the origin maps to 0; a point ahead along the heading lies on +x.
    np.testing.assert_allclose(
        np.hypot(*np.moveaxis(local, -1, 0)), np.hypot(*np.moveaxis(xy - origin, -1, 0)), rtol=1e-12
    )
    np.testing.assert_array_equal(to_frame(origin, origin, heading), 0.0)
    ahead = origin + 5.0 * np.stack([np.cos(heading), np.sin(heading)], -1)
    np.testing.assert_allclose(to_frame(ahead, origin, heading), np.broadcast_to([5.0, 0.0], (7, 1, 2)), atol=1e-9)
    # Scalar frames too (the synthetic map, the raster frame).
    np.testing.assert_allclose(from_frame(to_frame(xy, np.array([3.0, -4.0]), 0.7), [3.0, -4.0], 0.7), xy, atol=1e-9)


def test_rotate_turns_counter_clockwise_and_to_frame_without_origin_undoes_it(rng):
    np.testing.assert_allclose(rotate(np.array([1.0, 0.0]), np.pi / 2), [0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(rotate(np.array([0.0, 1.0]), np.pi / 2), [-1.0, 0.0], atol=1e-15)
    v = rng.normal(0, 10, (50, 2))
    angle = rng.uniform(-np.pi, np.pi, 50)
    np.testing.assert_allclose(to_frame(rotate(v, angle), None, angle), v, atol=1e-12)
    np.testing.assert_array_equal(to_frame(v, None, angle), to_frame(v, np.zeros(2), angle))


def test_frames_give_the_bits_of_the_written_out_formulas(rng):
    # What kraken.features.agents, kraken.format.sample and kraken.synth.scenario wrote inline
    # before: the shard bytes depend on these staying the same to the bit.
    xy = rng.uniform(-200, 200, (9, 11, 2)).astype(np.float32)
    origin = rng.uniform(-200, 200, (9, 2)).astype(np.float32)
    heading = rng.uniform(-np.pi, np.pi, 9)
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    d = xy - origin[:, None, :]
    old = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)
    np.testing.assert_array_equal(to_frame(xy, origin[:, None, :], heading[:, None]), old)

    angle, shift = 0.83, np.array([1234.5, -876.25])
    c, s = math.cos(angle), math.sin(angle)
    x, y = xy[..., 0].astype(np.float64), xy[..., 1].astype(np.float64)
    old = np.stack([c * x - s * y + shift[0], s * x + c * y + shift[1]], axis=-1)
    np.testing.assert_array_equal(from_frame(xy.astype(np.float64), shift, angle), old)
    np.testing.assert_array_equal(rotate(xy.astype(np.float64), angle), np.stack([c * x - s * y, s * x + c * y], -1))
