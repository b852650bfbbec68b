"""Waymo motion-prediction metrics (minADE, minFDE, miss rate, overlap rate, mAP, soft mAP) in NumPy."""

from kraken.metrics.batch import MotionMetricsBatch
from kraken.metrics.config import (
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
from kraken.metrics.gmp import Criterion, Elimination, GmpConfig, GmpTypeConfig, greedy_mode_processing
from kraken.metrics.ground_truth import GroundTruth, ground_truth_from_sample, ground_truth_from_scene
from kraken.metrics.motion import (
    OUTPUT_OBJECT_TYPES,
    MotionMetrics,
    MotionMetricsAccumulator,
    TrajectoryType,
    average_precision,
    classify_trajectories,
    motion_metrics,
    output_names,
    precision_recall,
)

__all__ = [
    "MotionMetricsBatch",
    "CHALLENGE_CONFIG",
    "MeasurementStep",
    "MotionMetricsConfig",
    "config_from_dict",
    "config_from_json",
    "config_from_proto_bytes",
    "config_from_text",
    "config_to_proto_bytes",
    "config_to_text",
    "Criterion",
    "Elimination",
    "GmpConfig",
    "GmpTypeConfig",
    "greedy_mode_processing",
    "GroundTruth",
    "ground_truth_from_sample",
    "ground_truth_from_scene",
    "OUTPUT_OBJECT_TYPES",
    "MotionMetrics",
    "MotionMetricsAccumulator",
    "TrajectoryType",
    "average_precision",
    "classify_trajectories",
    "motion_metrics",
    "output_names",
    "precision_recall",
]
