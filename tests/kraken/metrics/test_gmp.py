"""Tests of Greedy Mode Processing on hand-made modes."""

from __future__ import annotations

import numpy as np
import pytest

from kraken.metrics.boxes import trajectory_headings
from kraken.metrics.gmp import (
    Criterion,
    Elimination,
    GmpConfig,
    GmpTypeConfig,
    coincidence_matrix,
    greedy_mode_processing,
    mode_headings,
)


def straight(end_y: float, end_x: float = 80.0) -> np.ndarray:
    """16 points along +x to (end_x, end_y), linear in time."""
    t = (np.arange(16) + 1) / 16
    return np.stack([end_x * t, end_y * t], axis=-1)


# Modes 0 and 1 differ by 0.2 m laterally at 8 s; mode 2 is 20 m off; mode 3 is 10 m off.
MODES = np.stack([straight(0.0), straight(0.2), straight(20.0), straight(-10.0)])[None]
PROB = np.array([[0.4, 0.3, 0.2, 0.1]])
FAST = np.array([15.0])  # above the speed upper bound: scale 1


@pytest.mark.parametrize("elimination", list(Elimination))
def test_near_identical_modes_merge_and_far_modes_survive(elimination):
    config = GmpConfig(vehicle=GmpTypeConfig(Criterion.FINAL, 1.0, elimination))
    traj, prob, valid = greedy_mode_processing(MODES, PROB, FAST, np.array([1]), config)
    assert valid.tolist() == [[True, False, True, True]]
    np.testing.assert_allclose(prob, [[0.7, 0.0, 0.2, 0.1]])
    assert prob.sum() == pytest.approx(PROB.sum()) == pytest.approx(1.0)
    expected = {
        Elimination.KEEP_MOST_PROBABLE: MODES[0, 0],
        Elimination.AVERAGE: (MODES[0, 0] + MODES[0, 1]) / 2,
        Elimination.WEIGHTED_AVERAGE: (0.4 * MODES[0, 0] + 0.3 * MODES[0, 1]) / 0.7,
    }[elimination]
    np.testing.assert_allclose(traj[0, 0], expected)
    np.testing.assert_array_equal(traj[0, 2:], MODES[0, 2:])  # survivors alone are unchanged


def test_threshold_is_in_speed_scaled_hit_windows():
    # 2 m apart laterally at 8 s: inside the 3 m window at scale 1, outside 1.5 m at scale 0.5.
    modes = np.stack([straight(0.0), straight(2.0)])[None]
    config = GmpTypeConfig(Criterion.FINAL, 1.0)
    assert coincidence_matrix(modes, np.array([15.0]), config)[0, 0, 1]
    assert not coincidence_matrix(modes, np.array([0.0]), config)[0, 0, 1]
    assert coincidence_matrix(modes, np.array([0.0]), GmpTypeConfig(Criterion.FINAL, 1.5))[0, 0, 1]


def test_all_steps_criterion_needs_every_measurement_point():
    # Same end point, but 3 m apart laterally at 3 s (window 1 m there): FINAL merges, ALL_STEPS does not.
    bent = straight(0.0)
    bent[5:9, 1] = 3.0
    modes = np.stack([straight(0.0), bent])[None]
    assert coincidence_matrix(modes, FAST, GmpTypeConfig(Criterion.FINAL))[0, 0, 1]
    assert not coincidence_matrix(modes, FAST, GmpTypeConfig(Criterion.ALL_STEPS))[0, 0, 1]


def test_config_per_type_and_unlisted_types_pass_through():
    config = GmpConfig(vehicle=GmpTypeConfig(threshold=1.0), pedestrian=GmpTypeConfig(threshold=0.0))
    traj = np.concatenate([MODES, MODES, MODES])
    prob = np.concatenate([PROB, PROB, PROB])
    out, p, valid = greedy_mode_processing(traj, prob, np.full(3, 15.0), np.array([1, 2, 4]), config)
    assert valid.sum(1).tolist() == [3, 4, 4]
    np.testing.assert_allclose(p.sum(1), 1.0)
    np.testing.assert_array_equal(out[1:], traj[1:])


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match=r"threshold should be >= 0"):
        GmpTypeConfig(threshold=-1.0)
    with pytest.raises(ValueError, match=r"traj should be \(B, K, P, 2\)"):
        greedy_mode_processing(MODES[0], PROB, FAST, np.array([1]))


def test_still_modes_are_windowed_along_the_agents_heading():
    # A standing agent facing +y (heading pi/2) with two still modes 2 m apart along y: along
    # its heading that is longitudinal (6 m x 0.5 at 8 s: coincide); with the old atan2(0, 0) = 0
    # heading it was lateral (3 m x 0.5 = 1.5 m: apart).
    still = np.zeros((16, 2))
    modes = np.stack([still, still + [0.0, 2.0]])[None]
    cfg = GmpTypeConfig(Criterion.FINAL, 1.0)
    slow = np.array([0.0])
    assert coincidence_matrix(modes, slow, cfg, agent_heading=np.array([np.pi / 2]))[0, 0, 1]
    assert not coincidence_matrix(modes, slow, cfg, agent_heading=np.array([0.0]))[0, 0, 1]
    # greedy_mode_processing passes the heading through.
    _, prob, valid = greedy_mode_processing(
        modes, np.array([[0.6, 0.4]]), slow, np.array([1]), GmpConfig(vehicle=cfg), heading=np.array([np.pi / 2])
    )
    assert valid.tolist() == [[True, False]] and prob[0, 0] == pytest.approx(1.0)


def test_a_mode_that_stops_keeps_its_last_direction():
    # Moves along +y for 2 s, then stands: its later points face +y, not the agent's heading 0.
    t = np.minimum(np.arange(16) + 1, 4) * 2.0
    mode = np.stack([np.zeros(16), t], axis=-1)
    h = mode_headings(mode[None, None], np.array([0.0]))[0, 0]
    np.testing.assert_allclose(h[4:], np.pi / 2)
    moving = straight(10.0)
    np.testing.assert_allclose(
        mode_headings(moving[None, None], np.array([1.0])), trajectory_headings(moving[None, None])
    )
