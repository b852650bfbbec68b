"""Scoring a prediction file against ground truth: the op's batches, the metrics table.

Marginal (motion) scoring feeds one group per predicted agent (N = 1); joint (interaction)
scoring one group of the objects_of_interest pair (M = 1, N = 2), see kraken.metrics.joint.
Ground truth comes as `GroundTruth` by scenario id (kraken.metrics.ground_truth; the CLI's
kraken.cli.scoring_files loads it from files).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from kraken.errors import UserError
from kraken.metrics.batch import MotionMetricsBatch
from kraken.metrics.config import CHALLENGE_CONFIG, MotionMetricsConfig
from kraken.metrics.gmp import GmpConfig, greedy_mode_processing, op_points
from kraken.metrics.ground_truth import NUM_TRACK_STEPS, GroundTruth, current_speed, op_ground_truth
from kraken.metrics.joint import JointConfig, joint_batches, joint_predictions
from kraken.metrics.motion import MotionMetrics, MotionMetricsAccumulator

__all__ = [
    "apply_gmp",
    "marginal_batches",
    "score_predictions",
    "accumulate_predictions",
    "metrics_summary",
    "format_table",
    "format_buckets",
]


def apply_gmp(predictions, ground_truth: dict[str, GroundTruth], config: GmpConfig):
    """Greedy Mode Processing of a whole Predictions object.

    Eliminated modes keep a copy of their agent's most probable survivor with probability 0
    (a duplicate at the lowest score leaves every metric unchanged), so K stays fixed.

    Returns:
      (trajectory float32 (P, K, T, 2), probability float32 (P, K), alive bool (P, K)).
    """
    speed = np.zeros(predictions.num_agents)
    for s, sid in enumerate(predictions.scenario_ids):
        rows = np.flatnonzero(predictions.scenario_index == s)
        if len(rows) and sid in ground_truth:
            speed[rows] = current_speed(ground_truth[sid], predictions.object_id[rows])
    traj, prob, alive = greedy_mode_processing(
        predictions.trajectory,
        predictions.probability,
        speed,
        predictions.object_type,
        config,
        heading=predictions.heading,
    )
    best = np.argmax(np.where(alive, prob, -1.0), axis=1)
    fill = traj[np.arange(len(best)), best]
    traj = np.where(alive[:, :, None, None], traj, fill[:, None])
    return traj.astype(np.float32), prob.astype(np.float32), alive


def marginal_batches(
    predictions,
    ground_truth: dict[str, GroundTruth],
    trajectory=None,
    probability=None,
    all_agents: bool = False,
    batch_scenarios: int = 64,
    config: MotionMetricsConfig = CHALLENGE_CONFIG,
) -> Iterator[MotionMetricsBatch]:
    """The op's arguments, batch by batch, for marginal scoring of a prediction file.

    Args:
      predictions: kraken.format.predictions.Predictions.
      ground_truth: GroundTruth by scenario id.
      trajectory, probability: replacements for the file's (e.g. after GMP), same shapes.
      all_agents: score every predicted agent with ground truth, not only tracks_to_predict.

    Raises:
      UserError: a tracks_to_predict agent without predictions, or a predicted scenario
        without ground truth.
    """
    trajectory = predictions.trajectory if trajectory is None else trajectory
    probability = predictions.probability if probability is None else probability
    points = op_points(np.asarray(trajectory), config)  # [P, K, 16, 2]
    groups = []
    for s, sid in enumerate(predictions.scenario_ids):
        rows = np.flatnonzero(predictions.scenario_index == s)
        if len(rows) == 0:  # listed without predictions (e.g. a subset): not scored
            continue
        if sid not in ground_truth:
            raise UserError(f"scenario {sid} has predictions but no ground truth in --data")
        gt = ground_truth[sid]
        ids = predictions.object_id[rows]
        if not all_agents:
            missing = sorted(set(gt.tracks_to_predict.tolist()) - set(ids.tolist()))
            if missing:
                raise UserError(
                    f"scenario {sid}: tracks_to_predict {missing} have no predictions "
                    f"(predicted: {sorted(ids.tolist())})"
                )
            keep = np.isin(ids, gt.tracks_to_predict)
        else:
            keep = gt.rows(ids) >= 0
        groups.append((sid, gt, rows[keep]))
    for lo in range(0, len(groups), batch_scenarios):
        chunk = groups[lo : lo + batch_scenarios]
        B = len(chunk)
        A = max(len(g[1].object_id) for g in chunk)
        M = max(1, max(len(g[2]) for g in chunk))
        K = points.shape[1]
        out = MotionMetricsBatch(
            prediction_trajectory=np.zeros((B, M, K, 1, points.shape[2], 2), np.float32),
            prediction_score=np.zeros((B, M, K), np.float32),
            ground_truth_trajectory=np.full((B, A, NUM_TRACK_STEPS, 7), -1.0, np.float32),
            ground_truth_is_valid=np.zeros((B, A, NUM_TRACK_STEPS), bool),
            prediction_ground_truth_indices=np.zeros((B, M, 1), np.int64),
            prediction_ground_truth_indices_mask=np.zeros((B, M, 1), bool),
            object_type=np.full((B, A), -1, np.int64),
            object_id=np.full((B, A), -1, np.int64),
            scenario_id=np.array([g[0] for g in chunk]),
        )
        for b, (_, gt, rows) in enumerate(chunk):
            origin = predictions.origin[predictions.scenario_index[rows[0]]] if len(rows) else 0.0
            a = len(gt.object_id)
            out.ground_truth_trajectory[b, :a], out.ground_truth_is_valid[b, :a] = op_ground_truth(gt, origin)
            out.object_type[b, :a] = gt.object_type
            out.object_id[b, :a] = gt.object_id
            out.object_id[b, a:] = -1 - np.arange(A - a)  # unique ids for the padding
            m = len(rows)
            out.prediction_trajectory[b, :m, :, 0] = points[rows]
            out.prediction_score[b, :m] = probability[rows]
            out.prediction_ground_truth_indices[b, :m, 0] = gt.rows(predictions.object_id[rows])
            out.prediction_ground_truth_indices_mask[b, :m, 0] = True
        out.validate(config)
        yield out


def score_predictions(predictions, ground_truth: dict[str, GroundTruth], **options) -> MotionMetrics:
    """Metrics of a prediction file: `accumulate_predictions`' result, with its keyword options
    (gmp, joint, all_agents, config, batch_scenarios)."""
    return accumulate_predictions(predictions, ground_truth, **options).result()


def accumulate_predictions(
    predictions,
    ground_truth: dict[str, GroundTruth],
    gmp: GmpConfig | None = None,
    joint: JointConfig | None = None,
    all_agents: bool = False,
    config: MotionMetricsConfig = CHALLENGE_CONFIG,
    batch_scenarios: int = 64,
) -> MotionMetricsAccumulator:
    """Scores a prediction file, optionally after GMP (marginal) or as pairwise joint predictions;
    `score_predictions` reads its metrics from this accumulator (its bucket_report says where mAP goes).

    Args:
      joint: None for marginal scoring, or a kraken.metrics.joint.JointConfig to score the
        objects_of_interest pairs built from the marginal predictions (scenarios without a
        pair are skipped).
    """
    acc = MotionMetricsAccumulator(config)
    if joint is not None:
        jp = joint_predictions(predictions, ground_truth, joint)
        for batch in joint_batches(jp, ground_truth, config=config, batch_scenarios=batch_scenarios):
            acc.add(batch)
        return acc
    traj = prob = None
    if gmp is not None:
        traj, prob, _ = apply_gmp(predictions, ground_truth, gmp)
    for batch in marginal_batches(predictions, ground_truth, traj, prob, all_agents, batch_scenarios, config):
        acc.add(batch)
    return acc


_METRICS = ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision", "soft_mean_average_precision")
_SHORT = {
    "min_ade": "minADE",
    "min_fde": "minFDE",
    "miss_rate": "MissRate",
    "overlap_rate": "OverlapRate",
    "mean_average_precision": "mAP",
    "soft_mean_average_precision": "softmAP",
}


def metrics_summary(metrics: MotionMetrics, config: MotionMetricsConfig = CHALLENGE_CONFIG) -> dict:
    """The cells plus averages: per type over steps, per step over types, and overall (seen cells only).

    Returns:
      {"cells": {"TYPE_VEHICLE_5": {...}, ...}, "by_type": {"TYPE_VEHICLE": {...}}, "by_step":
      {"5": {...}}, "average": {...}} with the six metrics and num_objects (objects scored: a
      type's count is its largest over the steps); averages are plain means over the seen
      cells, as the leaderboard averages.
    """
    cells = metrics.as_dict()
    for i, name in enumerate(metrics.names):
        cells[name]["num_objects"] = int(metrics.num_objects[i])
    steps = [str(s) for s in config.measurement_steps]

    types = sorted({n.rsplit("_", 1)[0] for n in metrics.names}, key=lambda t: metrics.names.index(f"{t}_{steps[0]}"))
    objects = {t: max(cells[f"{t}_{s}"]["num_objects"] for s in steps) for t in types}

    def mean(names, num_objects):
        seen = [cells[n] for n in names if cells[n]["valid"]]
        if not seen:
            return None
        row = {k: float(np.mean([c[k] for c in seen])) for k in _METRICS}
        row["num_objects"] = int(num_objects)
        return row

    by_type = {t: mean([f"{t}_{s}" for s in steps], objects[t]) for t in types}
    by_step = {
        s: mean([f"{t}_{s}" for t in types], sum(cells[f"{t}_{s}"]["num_objects"] for t in types)) for s in steps
    }
    return {
        "cells": cells,
        "by_type": {k: v for k, v in by_type.items() if v},
        "by_step": {k: v for k, v in by_step.items() if v},
        "average": mean(list(metrics.names), sum(objects.values())),
    }


def format_table(summary: dict, config: MotionMetricsConfig = CHALLENGE_CONFIG) -> str:
    """A fixed-width text table of metrics_summary: one row per seen cell, then the averages."""
    head = f"{'cell':<22}" + "".join(f"{_SHORT[k]:>12}" for k in _METRICS) + f"{'objects':>9}"
    lines = [head, "-" * len(head)]

    def row(label, values):
        return f"{label:<22}" + "".join(f"{values[k]:>12.4f}" for k in _METRICS) + f"{values['num_objects']:>9d}"

    for name, values in summary["cells"].items():
        if values["valid"]:
            s = int(name.rsplit("_", 1)[1])
            lines.append(row(f"{name} ({config.seconds(s):g}s)", values))
    lines.append("-" * len(head))
    for t, values in summary["by_type"].items():
        lines.append(row(f"{t} (avg)", values))
    for s, values in summary["by_step"].items():
        lines.append(row(f"step {s} ({config.seconds(int(s)):g}s, avg)", values))
    if summary["average"]:
        lines.append(row("AVERAGE", summary["average"]))
    return "\n".join(lines)


def format_buckets(rows: list[dict], config: MotionMetricsConfig = CHALLENGE_CONFIG) -> str:
    """A fixed-width text table of MotionMetricsAccumulator.bucket_report."""
    head = f"{'cell':<24}{'bucket':<16}{'objects':>8}{'hits':>6}{'hit share':>11}{'AP':>8}"
    lines = [head, "-" * len(head)]
    for r in rows:
        cell = f"{r['type']}_{r['measurement_step']} ({config.seconds(r['measurement_step']):g}s)"
        lines.append(
            f"{cell:<24}{r['bucket']:<16}{r['trajectories']:>8d}{r['hits']:>6d}{r['hit_share']:>11.3f}"
            f"{r['average_precision']:>8.3f}"
        )
    return "\n".join(lines)
