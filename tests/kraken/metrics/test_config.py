"""Tests of kraken.metrics.config: the challenge preset, validation and the proto readers/writers."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest

from kraken.metrics import (
    CHALLENGE_CONFIG,
    MeasurementStep,
    MotionMetricsConfig,
    config_from_dict,
    config_from_json,
    config_from_proto_bytes,
    config_from_text,
    config_to_proto_bytes,
    config_to_text,
)

CHALLENGE_TEXT = """
track_steps_per_second: 10
prediction_steps_per_second: 2
track_history_samples: 10
track_future_samples: 80
speed_lower_bound: 1.4
speed_upper_bound: 11.0
speed_scale_lower: 0.5
speed_scale_upper: 1.0
step_configurations { measurement_step: 5 lateral_miss_threshold: 1.0 longitudinal_miss_threshold: 2.0 }
step_configurations { measurement_step: 9 lateral_miss_threshold: 1.8 longitudinal_miss_threshold: 3.6 }
step_configurations {
  measurement_step: 15  # 8 s
  lateral_miss_threshold: 3.0
  longitudinal_miss_threshold: 6.0
}
max_predictions: 6
"""


def test_challenge_config_values():
    c = CHALLENGE_CONFIG
    assert (c.ratio, c.current_step, c.num_track_steps, c.num_prediction_steps) == (5, 10, 91, 16)
    assert c.measurement_steps == (5, 9, 15)
    assert [c.seconds(s) for s in c.measurement_steps] == [3.0, 5.0, 8.0]
    assert c.track_step(0) == 15 and c.track_step(15) == 90
    assert c.step_configurations[1].lateral_miss_threshold == float(np.float32(1.8))  # proto floats
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.max_predictions = 8


def test_readers_round_trip():
    assert config_from_text(CHALLENGE_TEXT) == CHALLENGE_CONFIG
    assert config_from_text(config_to_text(CHALLENGE_CONFIG)) == CHALLENGE_CONFIG
    assert config_from_proto_bytes(config_to_proto_bytes(CHALLENGE_CONFIG)) == CHALLENGE_CONFIG
    camel = {
        "trackStepsPerSecond": 10,
        "maxPredictions": 6,
        "stepConfigurations": [
            {"measurementStep": 5, "lateralMissThreshold": 1.0, "longitudinalMissThreshold": 2.0},
            {"measurementStep": 9, "lateralMissThreshold": 1.8, "longitudinalMissThreshold": 3.6},
            {"measurementStep": 15, "lateralMissThreshold": 3.0, "longitudinalMissThreshold": 6.0},
        ],
    }
    assert config_from_json(json.dumps(camel)) == CHALLENGE_CONFIG  # the rest are proto defaults
    assert (
        config_from_dict(
            {
                "step_configurations": [{"measurement_step": 3}],
                "track_future_samples": 4,
                "prediction_steps_per_second": 10,
                "track_history_samples": 0,
            }
        ).num_prediction_steps
        == 4
    )


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (dict(prediction_steps_per_second=20), "should not exceed track_steps_per_second"),
        (dict(prediction_steps_per_second=3), "should be a multiple of prediction_steps_per_second"),
        (dict(step_configurations=(MeasurementStep(16, 1, 2),)), r"measurement_step should be in \[0, 16\), got 16"),
        (dict(step_configurations=()), "at least one MeasurementStep"),
        (dict(speed_lower_bound=11.0), "speed_lower_bound should be below speed_upper_bound"),
        (dict(max_predictions=0), "max_predictions should be >= 1, got 0"),
    ],
)
def test_invalid_config_raises(kwargs, message):
    fields = {f.name: getattr(CHALLENGE_CONFIG, f.name) for f in dataclasses.fields(CHALLENGE_CONFIG)}
    with pytest.raises(ValueError, match=message):
        MotionMetricsConfig(**{**fields, **kwargs})


def test_bad_text_and_keys_raise():
    with pytest.raises(ValueError, match="no field 'max_prediction'"):
        config_from_dict({"max_prediction": 6})
    with pytest.raises(ValueError, match="unclosed"):
        config_from_text("step_configurations { measurement_step: 5")


@pytest.mark.etl
def test_matches_official_proto():
    os.environ["CUDA_VISIBLE_DEVICES"] = ""
    from google.protobuf import json_format, text_format
    from waymo_open_dataset.protos import motion_metrics_pb2

    proto = text_format.Parse(CHALLENGE_TEXT, motion_metrics_pb2.MotionMetricsConfig())
    assert config_to_proto_bytes(CHALLENGE_CONFIG) == proto.SerializeToString()
    assert config_from_proto_bytes(proto.SerializeToString()) == CHALLENGE_CONFIG
    assert config_from_json(json_format.MessageToJson(proto)) == CHALLENGE_CONFIG
    parsed = text_format.Parse(config_to_text(CHALLENGE_CONFIG), motion_metrics_pb2.MotionMetricsConfig())
    assert parsed == proto


def test_speed_scale_is_flat_outside_the_bounds_and_linear_between():
    speed = np.array([0.0, 1.0, 1.4, 6.2, 11.0, 30.0])
    np.testing.assert_allclose(CHALLENGE_CONFIG.speed_scale(speed), [0.5, 0.5, 0.5, 0.75, 1.0, 1.0], rtol=1e-6)
    other = dataclasses.replace(CHALLENGE_CONFIG, speed_lower_bound=2.0, speed_upper_bound=4.0, speed_scale_lower=0.2)
    np.testing.assert_allclose(other.speed_scale(np.array([1.0, 3.0, 5.0])), [0.2, 0.6, 1.0], rtol=1e-6)
