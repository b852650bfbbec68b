"""kraken/metrics/batch.py: the op's nine arguments as one checked MotionMetricsBatch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kraken.metrics import CHALLENGE_CONFIG, MotionMetricsAccumulator, MotionMetricsBatch, motion_metrics
from kraken.metrics.synthetic import random_batch


@pytest.mark.parametrize("joint", [False, True])
def test_a_batch_scores_as_its_arguments_do(joint):
    args = random_batch(np.random.default_rng(7), joint=joint)
    batch = MotionMetricsBatch.from_arguments(CHALLENGE_CONFIG, **args)
    assert batch.object_id.dtype == np.int64 and batch.scenario_id.tolist() == ["0", "1", "2", "3"]
    acc = MotionMetricsAccumulator()
    acc.add(batch)
    want = motion_metrics(**args)
    got = acc.result()
    for name in want.ALL_OUTPUTS:
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    again = motion_metrics(**batch.arguments())
    np.testing.assert_array_equal(again.mean_average_precision, want.mean_average_precision)


@pytest.mark.parametrize(
    "field, change, message",
    [
        ("prediction_score", lambda a: a[:, :-1], "prediction_score should have shape"),
        ("ground_truth_is_valid", lambda a: a[:, :, :90], "ground_truth_is_valid should have shape"),
        ("object_type", lambda a: a[:-1], "object_type should have shape"),
        ("object_id", lambda a: a[:, :3], "object_id should have shape"),
        ("scenario_id", lambda a: a[:2], "scenario_id should have shape"),
        (
            "prediction_trajectory",
            lambda a: a[..., :15, :],
            r"prediction_trajectory should have shape \[B, M, K, N, 16, 2\]",
        ),
        ("prediction_ground_truth_indices", lambda a: a + 100, r"should be in \[0, 8\) where the mask is set"),
    ],
)
def test_validate_names_the_argument_and_both_shapes(field, change, message):
    batch = MotionMetricsBatch.from_arguments(CHALLENGE_CONFIG, **random_batch(np.random.default_rng(3)))
    bad = dataclasses.replace(batch, **{field: change(getattr(batch, field))})
    with pytest.raises(ValueError, match=message):
        bad.validate(CHALLENGE_CONFIG)
    with pytest.raises(ValueError, match=message):
        MotionMetricsBatch.from_arguments(CHALLENGE_CONFIG, **bad.arguments())


def test_from_arguments_refuses_float_indices():
    args = random_batch(np.random.default_rng(3))
    args["prediction_ground_truth_indices"] = args["prediction_ground_truth_indices"].astype(np.float32)
    with pytest.raises(ValueError, match="prediction_ground_truth_indices should have an integer dtype"):
        MotionMetricsBatch.from_arguments(CHALLENGE_CONFIG, **args)
