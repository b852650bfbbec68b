"""How well mode probabilities rank: per type and horizon, the top mode's reliability, entropy,
how often the best mode is the most probable, duplicate modes, and how constant-velocity the
ground truth is. numpy only (both environments).

    from kraken.cli.scoring_files import load_ground_truth
    from kraken.metrics.calibration import mode_calibration, format_calibration
    report = mode_calibration(predictions, load_ground_truth("val/*.tfrecord*"))
    print(format_calibration(report))

A "hit" is the Waymo one (kraken.metrics.motion): the mode's point at the measurement step lies
within the lateral and longitudinal miss thresholds, in the ground truth's heading frame,
scaled by the agent's initial speed. mAP sorts every prediction of a type and trajectory class
by its probability, so what it rewards is that a more probable mode is more often a hit, across
agents; `top_auc` measures exactly that for the top mode (0.5: the probability says nothing).
"""

from __future__ import annotations

import math

import numpy as np

from kraken.geometry import to_frame
from kraken.metrics.config import CHALLENGE_CONFIG, MotionMetricsConfig
from kraken.metrics.gmp import Criterion, GmpTypeConfig, coincidence_matrix, op_points
from kraken.scene.codes import ObjectType
from kraken.scene.timeline import CURRENT_INDEX

__all__ = ["hits", "roc_auc", "mode_calibration", "format_calibration", "PROBABILITY_BINS"]

PROBABILITY_BINS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0001)
_TYPES = {t: t.name.lower() for t in (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST)}
_C = CURRENT_INDEX


def hits(
    points: np.ndarray,
    gt_xy: np.ndarray,
    gt_heading: np.ndarray,
    speed: np.ndarray,
    lateral: float,
    longitudinal: float,
    cfg: MotionMetricsConfig = CHALLENGE_CONFIG,
) -> np.ndarray:
    """Whether each mode's point is a Waymo hit.

    Args:
      points: float (N, K, 2) predicted points at one measurement step.
      gt_xy: float (N, 2) ground truth there; gt_heading: float (N,) its heading.
      speed: float (N,) initial speed (m/s).
      lateral, longitudinal: the step's miss thresholds (m, before speed scaling).

    Returns:
      bool (N, K).
    """
    local = to_frame(points, gt_xy[:, None], gt_heading[:, None])
    lon, lat = local[..., 0], local[..., 1]
    scale = cfg.speed_scale(speed)[:, None]
    return (np.abs(lat) <= lateral * scale) & (np.abs(lon) <= longitudinal * scale)


def roc_auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Probability that a random positive scores above a random negative (ties count half); NaN
    without both classes."""
    score, positive = np.asarray(score, np.float64), np.asarray(positive, bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    order = np.argsort(score, kind="stable")
    ranks = np.empty(len(score))
    sorted_scores = score[order]
    # Average ranks over ties.
    _, start, counts = np.unique(sorted_scores, return_index=True, return_counts=True)
    avg = start + (counts - 1) / 2.0 + 1
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def _agent_arrays(predictions, ground_truth):
    """Per scored agent (tracks_to_predict with a valid current state): the scene-frame modes,
    probabilities, type, ground-truth xy, heading and validity (91 steps), initial speed, and
    the whole ground-truth track (91, 7) in the scene frame."""
    traj, prob, types, gt_xy, gt_h, gt_valid, speed, cur = [], [], [], [], [], [], [], []
    for s, sid in enumerate(predictions.scenario_ids):
        rows = np.flatnonzero(predictions.scenario_index == s)
        if not len(rows) or sid not in ground_truth:
            continue
        gt = ground_truth[sid]
        keep = rows[np.isin(predictions.object_id[rows], gt.tracks_to_predict)]
        g = gt.rows(predictions.object_id[keep])
        ok = (g >= 0) & gt.valid[np.maximum(g, 0), _C]
        keep, g = keep[ok], g[ok]
        origin = predictions.origin[s]
        traj.append(predictions.trajectory[keep])
        prob.append(predictions.probability[keep])
        types.append(predictions.object_type[keep])
        gt_xy.append(gt.trajectory[g, :, :2] - origin)
        gt_h.append(gt.trajectory[g, :, 4])
        gt_valid.append(gt.valid[g])
        speed.append(np.hypot(gt.trajectory[g, _C, 5], gt.trajectory[g, _C, 6]))
        full = gt.trajectory[g].copy()
        full[..., :2] -= origin
        cur.append(full)
    cat = np.concatenate
    return (
        cat(traj).astype(np.float64),
        cat(prob).astype(np.float64),
        cat(types),
        cat(gt_xy),
        cat(gt_h),
        cat(gt_valid),
        cat(speed),
        cat(cur),
    )


def mode_calibration(predictions, ground_truth: dict, config: MotionMetricsConfig = CHALLENGE_CONFIG) -> dict:
    """The ranking diagnostics of a prediction file, per object type and measurement step.

    Args:
      predictions: kraken.format.predictions.Predictions (80 steps a mode).
      ground_truth: GroundTruth by scenario id (kraken.metrics.ground_truth).

    Returns:
      {"cells": {"vehicle_8": {...}, ...}} with, over the agents whose ground truth is valid
      at that step: agents; top_hit (hit rate of the most probable mode), top_prob (its mean
      probability), any_hit (1 - miss rate), top_auc (roc_auc of the top probability for top
      hits), best_is_top (share where the mode closest to the ground truth is the most
      probable), entropy (mean, in units of log K), duplicates (mean number of other modes in
      the top mode's 1x hit window at 8 s), reliability [(bin low, agents, top_hit)], cv_hit
      (hit rate of the agent's own constant-velocity extrapolation: how constant-velocity the
      data is), classes {trajectory class: agents}, class_top_hit and class_any_hit {trajectory
      class: rate} (mAP is a mean over the classes).
    """
    from kraken.metrics.motion import TrajectoryType, classify_trajectories

    traj, prob, types, gt_xy, gt_h, gt_valid, speed, full = _agent_arrays(predictions, ground_truth)
    cur = full[:, _C]
    K = prob.shape[1]
    p = prob / np.maximum(prob.sum(1, keepdims=True), 1e-12)
    top = np.argmax(p, axis=1)
    n = np.arange(len(p))
    entropy = -(np.where(p > 0, p * np.log(np.maximum(p, 1e-12)), 0.0)).sum(1) / math.log(K)
    points = op_points(traj, config)
    dup = np.zeros(len(p))
    for t in _TYPES:
        rows = np.flatnonzero(types == t)
        if len(rows):
            c = coincidence_matrix(
                points[rows], speed[rows], GmpTypeConfig(Criterion.FINAL, 1.0), config, agent_heading=cur[rows, 4]
            )
            dup[rows] = c[np.arange(len(rows)), top[rows]].sum(-1) - 1
    cells = {}
    ratio = config.track_steps_per_second // config.prediction_steps_per_second
    for step in config.step_configurations:
        k = (step.measurement_step + 1) * ratio - 1  # index into the 80 future steps
        seconds = (k + 1) // config.track_steps_per_second
        g = _C + 1 + k
        valid = gt_valid[:, g]
        pt = traj[:, :, k]
        hit = hits(
            pt, gt_xy[:, g], gt_h[:, g], speed, step.lateral_miss_threshold, step.longitudinal_miss_threshold, config
        )
        dist = np.hypot(*(pt - gt_xy[:, g][:, None]).transpose(2, 0, 1))
        best = np.argmin(dist, axis=1)
        # The agent's constant-velocity point, scene frame.
        cv = gt_xy[:, _C] + cur[:, 5:7] * (k + 1) / config.track_steps_per_second
        cv_hit = hits(
            cv[:, None],
            gt_xy[:, g],
            gt_h[:, g],
            speed,
            step.lateral_miss_threshold,
            step.longitudinal_miss_threshold,
            config,
        )[:, 0]
        for t, name in _TYPES.items():
            m = valid & (types == t)
            if not m.any():
                continue
            top_hit = hit[n, top][m]
            top_p = p[n, top][m]
            rel = []
            for lo, hi in zip(PROBABILITY_BINS[:-1], PROBABILITY_BINS[1:]):
                b = (top_p >= lo) & (top_p < hi)
                rel.append((lo, int(b.sum()), float(top_hit[b].mean()) if b.any() else math.nan))
            classes = classify_trajectories(full[m], gt_valid[m], _C)
            names = {int(v): TrajectoryType(int(v)).name.lower() for v in np.unique(classes) if v >= 0}
            cells[f"{name}_{seconds}"] = {
                "agents": int(m.sum()),
                "top_hit": float(top_hit.mean()),
                "top_prob": float(top_p.mean()),
                "any_hit": float(hit[m].any(1).mean()),
                "top_auc": roc_auc(top_p, top_hit),
                "best_is_top": float((best == top)[m].mean()),
                "entropy": float(entropy[m].mean()),
                "duplicates": float(dup[m].mean()),
                "reliability": rel,
                "cv_hit": float(cv_hit[m].mean()),
                "classes": {names[c]: int((classes == c).sum()) for c in names},
                "class_top_hit": {names[c]: float(top_hit[classes == c].mean()) for c in names},
                "class_any_hit": {names[c]: float(hit[m].any(1)[classes == c].mean()) for c in names},
            }
    return {"cells": cells}


def format_calibration(report: dict) -> str:
    """One line per type and step."""
    head = (
        f"{'cell':<14}{'agents':>7}{'top_hit':>9}{'top_p':>7}{'any_hit':>9}{'AUC':>6}{'best=top':>9}"
        f"{'entropy':>8}{'dups':>6}{'cv_hit':>8}  reliability (top-p bin: agents/top_hit)"
    )
    lines = [head]
    for name, c in report["cells"].items():
        rel = " ".join(f"{lo:.1f}:{n}/{h:.2f}" if n else f"{lo:.1f}:0" for lo, n, h in c["reliability"])
        lines.append(
            f"{name:<14}{c['agents']:>7}{c['top_hit']:>9.3f}{c['top_prob']:>7.3f}{c['any_hit']:>9.3f}"
            f"{c['top_auc']:>6.2f}{c['best_is_top']:>9.3f}{c['entropy']:>8.3f}{c['duplicates']:>6.2f}"
            f"{c['cv_hit']:>8.3f}  {rel}"
        )
    return "\n".join(lines)
