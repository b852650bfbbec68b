"""Unit tests of kraken.metrics.motion: AP integration, trajectory classes, validation, pooling."""

from __future__ import annotations

import numpy as np
import pytest

from kraken.metrics import (
    CHALLENGE_CONFIG,
    MotionMetricsAccumulator,
    TrajectoryType,
    average_precision,
    classify_trajectories,
    config_to_proto_bytes,
    motion_metrics,
    output_names,
    precision_recall,
)
from kraken.metrics.boxes import average_angle, box_corners, boxes_overlap
from kraken.metrics.synthetic import random_batch

# --- PR curve and AP (motion_metrics_utils_test.cc) ------------------------------------------


def test_precision_recall_curve():
    p, r = precision_recall([0.3, 0.7, 0.4, 0.8, 0.5, 0.2], [True, False, True, True, False, True], 6)
    np.testing.assert_allclose(r, [1 / 6, 1 / 6, 1 / 6, 1 / 3, 0.5, 2 / 3], rtol=1e-6)
    np.testing.assert_allclose(p, [1, 0.5, 1 / 3, 0.5, 0.6, 2 / 3], rtol=1e-6)
    assert p.dtype == r.dtype == np.float32


def test_precision_recall_puts_false_positives_first_on_ties():
    p, r = precision_recall([0.8, 0.5, 0.5, 0.5, 0.5, 0.5], [True, False, True, True, False, False], 6)
    np.testing.assert_allclose(r, [1 / 6, 1 / 6, 1 / 6, 1 / 6, 1 / 3, 0.5], rtol=1e-6)
    np.testing.assert_allclose(p, [1, 0.5, 1 / 3, 1 / 4, 0.4, 0.5], rtol=1e-6)


def test_average_precision_vectors():
    assert average_precision(
        [0.3, 0.7, 0.4, 0.8, 0.5, 0.2], [True, True, False, True, False, False], 4
    ) == pytest.approx(0.65, abs=1e-6)
    assert average_precision(
        [0.8, 0.5, 0.5, 0.5, 0.5, 0.5], [True, False, True, True, False, False], 6
    ) == pytest.approx(1 / 3, abs=1e-6)
    assert average_precision([], [], 3) == 0.0
    assert average_precision([0.9, 0.1], [False, False], 2) == 0.0


# --- trajectory classification (ClassifyTrack(1, track) tests) -------------------------------


def _track(points) -> tuple[np.ndarray, np.ndarray]:
    """10 Hz states: heading towards the next point, velocity 10 * step; the last copies the previous."""
    xy = np.asarray(points, np.float64)
    d = np.diff(xy, axis=0)
    d = np.concatenate([d, d[-1:]])
    gt = np.zeros((len(xy), 7))
    gt[:, :2] = xy
    gt[:, 2:4] = 1.0
    gt[:, 4] = np.arctan2(d[:, 1], d[:, 0])
    gt[:, 5:7] = 10 * d
    return gt.astype(np.float32), np.ones(len(xy), bool)


STRAIGHT_LEFT = [
    (0, 0),
    (0, 2),
    (0, 4),
    (-0.5, 6),
    (-1.5, 8),
    (-2, 10),
    (-2.5, 12),
    (-3, 14),
    (-4, 16),
    (-5, 18),
    (-5.5, 20),
]
RIGHT_TURN = [(0, 0), (0, 2), (0, 4), (0.5, 6), (2, 8), (4, 10), (6, 12), (8, 14), (10, 16), (12, 18), (14, 20)]
U_TURN_1 = [(0, 0), (-2, 2), (-2, 4), (-4, 4), (-6, 2), (-7, 0), (-8, -2), (-9, -4), (-10, -6), (-12, -8), (-14, -10)]
U_BASE = [(0, 0), (-2, 0), (-4, 0), (-6, -2), (-6, -4), (-4, -6), (-2, -8), (0, -10), (2, -10)]
U_180, U_GT180, U_LT180 = U_BASE + [(4, -10), (6, -10)], U_BASE + [(4, -9), (6, -8)], U_BASE + [(4, -10), (6, -11)]


def _mirror_x(points):
    return [(-x, y) for x, y in points]


def _mirror_y(points):
    return [(x, -y) for x, y in points]


CLASS_CASES = [
    (TrajectoryType.STATIONARY, [(0, 0), (0, 0.1), (0, 0.2), (0, 0.3), (0, 0.4)]),
    (TrajectoryType.STRAIGHT, [(0, 0), (0, 1), (0, 2), (0, 3), (0, 4)]),
    (TrajectoryType.STRAIGHT, [(0, 0), (-1, 0.05), (-2, 0), (-3, -0.5), (-4, -0.5)]),
    (TrajectoryType.STRAIGHT_LEFT, STRAIGHT_LEFT),
    (TrajectoryType.STRAIGHT_RIGHT, _mirror_x(STRAIGHT_LEFT)),
    (TrajectoryType.RIGHT_TURN, RIGHT_TURN),
    (TrajectoryType.LEFT_TURN, _mirror_x(RIGHT_TURN)),
    (TrajectoryType.LEFT_U_TURN, U_TURN_1),
    (TrajectoryType.LEFT_U_TURN, U_180),
    (TrajectoryType.LEFT_U_TURN, U_GT180),
    (TrajectoryType.LEFT_U_TURN, U_LT180),
    (TrajectoryType.RIGHT_U_TURN, _mirror_y(U_180)),
    (TrajectoryType.RIGHT_U_TURN, _mirror_y(U_GT180)),
    (
        TrajectoryType.RIGHT_U_TURN,
        [(0, 0), (-2, 0), (-4, 0), (-6, 2), (-6, 4), (-4, 6), (-2, 8), (0, 10), (2, 10), (4, 11), (6, 12)],
    ),
    (TrajectoryType.RIGHT_U_TURN, _mirror_x(U_TURN_1)),
]


@pytest.mark.parametrize("expected,points", CLASS_CASES, ids=[f"{c[0].name}-{i}" for i, c in enumerate(CLASS_CASES)])
def test_classify_trajectory_is_rotation_invariant(expected, points):
    xy = np.asarray(points, np.float64)
    for angle in [0.0, 0.52, -1.0, *np.arange(-np.pi, np.pi, np.pi / 32)]:
        c, s = np.cos(angle), np.sin(angle)
        gt, valid = _track(xy @ np.array([[c, s], [-s, c]]))
        assert classify_trajectories(gt, valid, 1) == expected, f"rotated by {angle}"


def test_classify_trajectory_needs_current_and_a_later_state():
    gt, valid = _track([(0, 0), (0, 1), (0, 2), (0, 3), (0, 4)])
    assert classify_trajectories(gt, valid, 1) == TrajectoryType.STRAIGHT
    only_current = valid.copy()
    only_current[2:] = False
    assert classify_trajectories(gt, only_current, 1) == -1
    no_current = valid.copy()
    no_current[1] = False
    assert classify_trajectories(gt, no_current, 1) == -1
    # The end state is the last valid one: without the final turn the track is straight.
    gt, valid = _track(RIGHT_TURN)
    assert classify_trajectories(gt, valid, 1) == TrajectoryType.RIGHT_TURN
    short = valid.copy()
    short[3:] = False
    assert classify_trajectories(gt, short, 1) == TrajectoryType.STRAIGHT


# --- geometry ---------------------------------------------------------------------------------


def test_average_angle():
    assert average_angle(0.0, 0.0) == pytest.approx(0.0)
    assert average_angle(0.0, np.pi) == pytest.approx(np.pi / 2)
    assert average_angle(np.pi / 2, np.pi) == pytest.approx(3 * np.pi / 4)
    assert abs(average_angle(-np.pi + 0.05, np.pi - 0.05)) == pytest.approx(np.pi)


def test_boxes_overlap_needs_positive_area():
    unit = box_corners(0.0, 0.0, 0.0, 1.0, 1.0)
    touching = box_corners(1.0, 0.0, 0.0, 1.0, 1.0)
    overlapping = box_corners(0.9, 0.0, 0.0, 1.0, 1.0)
    rotated_clear = box_corners(1.25, 1.25, np.pi / 4, 1.0, 1.0)  # corner region, no contact
    placeholder = box_corners(0.2, 0.0, 0.3, -1.0, -1.0)  # WOMD -1 x -1 is a 1 x 1 box
    assert not boxes_overlap(unit, touching)
    assert boxes_overlap(unit, overlapping)
    assert not boxes_overlap(unit, rotated_clear)
    assert boxes_overlap(unit, placeholder)


# --- the op-shaped entry point ----------------------------------------------------------------


def test_output_layout_and_types():
    inputs = random_batch(np.random.default_rng(0), batch_size=4)
    result = motion_metrics(**inputs)
    assert (
        result.names
        == output_names()
        == (
            "TYPE_VEHICLE_5",
            "TYPE_VEHICLE_9",
            "TYPE_VEHICLE_15",
            "TYPE_PEDESTRIAN_5",
            "TYPE_PEDESTRIAN_9",
            "TYPE_PEDESTRIAN_15",
            "TYPE_CYCLIST_5",
            "TYPE_CYCLIST_9",
            "TYPE_CYCLIST_15",
        )
    )
    min_ade, min_fde, miss_rate, overlap_rate, mean_ap = result  # unpacks like the op's tuple
    for arr in (min_ade, min_fde, miss_rate, overlap_rate, mean_ap, result.soft_mean_average_precision):
        assert arr.shape == (9,) and arr.dtype == np.float32
    assert result.valid.dtype == bool and result.valid.shape == (9,)
    assert np.all((result.valid) | (min_ade == -1))
    table = result.as_dict()
    assert set(table) == set(result.names) and set(table["TYPE_VEHICLE_5"]) >= {"min_ade", "valid"}


def test_unseen_type_is_minus_one_and_seen_without_measurements_is_zero():
    inputs = random_batch(np.random.default_rng(1), batch_size=2, num_agents=4)
    inputs["object_type"][:] = 1  # vehicles only
    inputs["ground_truth_is_valid"][:, :, 11:] = False  # no future: nothing to measure but overlap
    result = motion_metrics(**inputs)
    assert result.valid.tolist() == [True] * 3 + [False] * 6
    assert result.min_ade[:3].tolist() == [0, 0, 0] and result.mean_average_precision[:3].tolist() == [0, 0, 0]
    assert np.all(result.min_ade[3:] == -1) and np.all(result.soft_mean_average_precision[3:] == -1)


def test_perfect_predictions_score_perfectly():
    inputs = random_batch(np.random.default_rng(2), batch_size=6, invalid_p=0.0, num_modes=6)
    steps = CHALLENGE_CONFIG.track_step(np.arange(16))
    idx = inputs["prediction_ground_truth_indices"][..., 0]
    truth = inputs["ground_truth_trajectory"][np.arange(6)[:, None], idx][:, :, steps, :2]
    inputs["prediction_trajectory"][:, :, 0, 0] = truth  # mode 0 is exact
    inputs["prediction_score"][:, :, 0] = 2.0  # and the most confident
    result = motion_metrics(**inputs)
    seen = result.valid
    assert np.all(result.min_ade[seen] == 0) and np.all(result.miss_rate[seen] == 0)
    assert np.all(result.mean_average_precision[seen] == 1) and np.all(result.soft_mean_average_precision[seen] == 1)


def test_accumulator_pools_like_one_call():
    inputs = random_batch(np.random.default_rng(3), batch_size=8, num_modes=6)
    whole = motion_metrics(**inputs)
    acc = MotionMetricsAccumulator()
    for half in (slice(0, 3), slice(3, 8)):
        acc.update(**{k: v[half] for k, v in inputs.items()}, scenario_id=np.arange(8)[half].astype(str))
    parts = acc.result()
    for name in whole.ALL_OUTPUTS:
        np.testing.assert_allclose(getattr(parts, name), getattr(whole, name), atol=1e-6, err_msg=name)
    assert parts.num_objects.tolist() == whole.num_objects.tolist()


def test_config_as_proto_bytes_and_extra_modes():
    inputs = random_batch(np.random.default_rng(4), batch_size=3, num_modes=8)
    a = motion_metrics(**inputs)
    b = motion_metrics(config=config_to_proto_bytes(CHALLENGE_CONFIG), **inputs)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    # Modes past max_predictions are ignored by everything except the overlap normalisation.
    trimmed = dict(
        inputs,
        prediction_trajectory=inputs["prediction_trajectory"][:, :, :6],
        prediction_score=inputs["prediction_score"][:, :, :6],
    )
    c = motion_metrics(**trimmed)
    for name in ("min_ade", "min_fde", "miss_rate", "mean_average_precision"):
        np.testing.assert_array_equal(getattr(a, name), getattr(c, name))


def test_positional_arguments_follow_the_op():
    inputs = random_batch(np.random.default_rng(5), batch_size=2)
    order = [
        "prediction_trajectory",
        "prediction_score",
        "ground_truth_trajectory",
        "ground_truth_is_valid",
        "prediction_ground_truth_indices",
        "prediction_ground_truth_indices_mask",
        "object_type",
    ]
    a = motion_metrics(*[inputs[k] for k in order], CHALLENGE_CONFIG, inputs["object_id"])
    b = motion_metrics(**inputs)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize(
    "change,message",
    [
        (
            lambda d: d.update(prediction_trajectory=d["prediction_trajectory"][..., :15, :]),
            r"prediction_trajectory should have shape \[B, M, K, N, 16, 2\]",
        ),
        (
            lambda d: d.update(ground_truth_trajectory=d["ground_truth_trajectory"][:, :, :80]),
            r"ground_truth_trajectory should have shape \(2, 6, 91, 7\)",
        ),
        (lambda d: d.update(prediction_score=d["prediction_score"][:, :, :2]), r"prediction_score should have shape"),
        (
            lambda d: d["prediction_ground_truth_indices"].__setitem__((0, 0, 0), 6),
            r"in \[0, 6\) where the mask is set, got 6 at \[0, 0, 0\]",
        ),
        (
            lambda d: d["object_type"].__setitem__((0, d["prediction_ground_truth_indices"][0, 0, 0]), 7),
            r"object_type should be a Track.ObjectType code in 0..4.*got 7",
        ),
        (
            lambda d: d.update(prediction_ground_truth_indices=d["prediction_ground_truth_indices"].astype(float)),
            r"should have an integer dtype",
        ),
        (lambda d: d.update(ground_truth_is_valid=np.zeros_like(d["ground_truth_is_valid"])), r"at least one agent"),
    ],
    ids=["points", "gt_steps", "scores", "index_range", "object_type", "index_dtype", "no_tracks"],
)
def test_bad_input_raises_value_error(change, message):
    inputs = random_batch(np.random.default_rng(6), batch_size=2, num_agents=6)
    inputs["prediction_ground_truth_indices_mask"][0, 0, 0] = True
    change(inputs)
    with pytest.raises(ValueError, match=message):
        motion_metrics(**inputs)


def test_bad_config_raises_value_error():
    with pytest.raises(ValueError, match="config should be a MotionMetricsConfig"):
        motion_metrics(*[None] * 7, config={"max_predictions": 6})
