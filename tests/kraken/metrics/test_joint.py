"""Tests of pairwise joint prediction: combinations, the collision filter, GMP on the composite."""

from __future__ import annotations

import numpy as np
import pytest

from kraken.metrics.gmp import GmpTypeConfig
from kraken.metrics.joint import (
    CollisionCriterion,
    JointConfig,
    collisions,
    joint_config_from_dict,
    joint_config_to_dict,
    joint_modes,
)

T = 80
t = (np.arange(T) + 1) * 0.1


def line(x0, y0, vx, vy):
    return np.stack([x0 + vx * t, y0 + vy * t], -1)


def crossing_pair():
    """Agent 1 drives +x through the origin at 10 m/s (reaching it at 2 s); agent 2 drives +y.

    Agent 2's mode 0 reaches the origin at 2 s too (collision with agent 1's mode 0); mode 1
    stops at y = -15; mode 2 crosses 1 s later. Agent 1's mode 2 drives 50 m to the side.
    """
    a1 = [line(-20, 0, 10, 0), line(-20, 0, 5, 0), line(-20, 50, 10, 0)]
    a2 = [line(0, -20, 0, 10), np.stack([np.zeros(T), np.minimum(-20 + 10 * t, -15)], -1), line(0, -30, 0, 10)]
    p1, p2 = np.array([0.5, 0.3, 0.2]), np.array([0.6, 0.3, 0.1])
    return np.stack(a1)[None], p1[None], np.stack(a2)[None], p2[None]


SIZE = np.array([[4.5, 2.0]])


def test_crossing_agents_colliding_combinations_are_removed():
    t1, p1, t2, p2 = crossing_pair()
    hit = collisions(t1, t2, SIZE, SIZE)[0]
    # (0, 0): both at the origin at 2 s; waiting (mode 1 of agent 2) or driving 50 m away
    # (mode 2 of agent 1) never collides.
    assert hit[0, 0]
    assert not hit[0, 1] and not hit[1, 1] and not hit[2, 0] and not hit[2, 2]
    config = JointConfig(gmp=GmpTypeConfig(threshold=0.0), num_modes=9)
    traj, prob, valid, combo = joint_modes(t1, p1, t2, p2, SIZE, SIZE, np.array([10.0]), np.array([10.0]), config)
    kept = {tuple(c) for c, v in zip(combo[0], valid[0]) if v}
    colliding = {(i, j) for i in range(3) for j in range(3) if hit[i, j]}
    assert kept == {(i, j) for i in range(3) for j in range(3)} - colliding
    assert (0, 0) not in kept
    # Shared probabilities: p1 * p2 of the combination, sorted, fillers at 0.
    for c, p, v in zip(combo[0], prob[0], valid[0]):
        assert p == pytest.approx(p1[0, c[0]] * p2[0, c[1]] if v else 0.0)
    assert np.all(np.diff(prob[0]) <= 0)
    np.testing.assert_allclose(traj[0, 0, 0], t1[0, combo[0, 0, 0]])
    np.testing.assert_allclose(traj[0, 0, 1], t2[0, combo[0, 0, 1]])


def test_collision_criteria():
    t1, p1, t2, p2 = crossing_pair()
    assert not collisions(t1, t2, SIZE, SIZE, JointConfig(collision=CollisionCriterion.NONE)).any()
    near = collisions(t1, t2, SIZE, SIZE, JointConfig(collision=CollisionCriterion.DISTANCE, distance=1.0))[0]
    assert near[0, 0] and not near[0, 1]
    # Tiny boxes pass each other unless they meet exactly.
    tiny = collisions(t1, t2, SIZE, SIZE, JointConfig(box_scale=0.01))[0]
    assert tiny.sum() <= collisions(t1, t2, SIZE, SIZE)[0].sum()


def test_gmp_on_composite_merges_only_when_both_agents_coincide():
    base1, base2 = line(-20, 0, 10, 0), line(5, -20, 0, 10)
    t1 = np.stack([base1, base1 + [0, 0.1], line(-20, 0, 5, 0)])[None]  # modes 0, 1 coincide
    t2 = np.stack([base2, line(5, -20, 0, 3)])[None]
    p1, p2 = np.array([[0.5, 0.3, 0.2]]), np.array([[0.7, 0.3]])
    config = JointConfig(collision=CollisionCriterion.NONE, gmp=GmpTypeConfig(threshold=1.0))
    traj, prob, valid, combo = joint_modes(t1, p1, t2, p2, SIZE, SIZE, np.array([10.0]), np.array([10.0]), config)
    # 6 combinations; (1, j) merges into (0, j): 4 survivors, probabilities still sum to 1.
    assert valid[0].sum() == 4
    assert prob[0].sum() == pytest.approx(1.0)
    assert prob[0, 0] == pytest.approx(0.8 * 0.7)
    assert tuple(combo[0, 0]) == (0, 0)


def test_all_colliding_keeps_combinations_and_config_round_trips():
    a = line(0, 0, 10, 0)[None, None]
    traj, prob, valid, _ = joint_modes(
        a, np.ones((1, 1)), a, np.ones((1, 1)), SIZE, SIZE, np.ones(1), np.ones(1), JointConfig(num_modes=1)
    )
    assert valid[0, 0] and prob[0, 0] == pytest.approx(1.0)
    config = JointConfig(collision="distance", distance=3.0, gmp=GmpTypeConfig(threshold=0.5, elimination="average"))
    assert joint_config_from_dict(joint_config_to_dict(config)) == config
    with pytest.raises(ValueError, match="unknown keys"):
        joint_config_from_dict({"bogus": 1})


def test_joint_gmp_windows_still_modes_along_each_agents_heading():
    # Agent 1 stands facing +y with two still modes 2 m apart along y: along its heading that is
    # longitudinal (inside the window, they coincide); along the scene's x axis it is lateral
    # (1.5 m window at standing speed: apart). Agent 2 drives away with one mode.
    still = np.zeros((T, 2))
    t1 = np.stack([still, still + [0.0, 2.0]])[None]
    t2 = line(50, 0, 10, 0)[None, None]
    p1, p2 = np.array([[0.6, 0.4]]), np.ones((1, 1))
    config = JointConfig(collision=CollisionCriterion.NONE, gmp=GmpTypeConfig(threshold=1.0))
    speeds = (np.zeros(1), np.array([10.0]))
    _, prob, valid, _ = joint_modes(t1, p1, t2, p2, SIZE, SIZE, *speeds, config, np.array([np.pi / 2]), np.zeros(1))
    assert valid[0].sum() == 1 and prob[0, 0] == pytest.approx(1.0)
    _, prob, valid, _ = joint_modes(t1, p1, t2, p2, SIZE, SIZE, *speeds, config, np.zeros(1), np.zeros(1))
    assert valid[0].sum() == 2 and prob[0, 0] == pytest.approx(0.6)
