"""Waymo motion and interaction prediction metrics in NumPy, a drop-in for `py_metrics_ops.motion_metrics`.

Written from the metrics' definitions in the Waymo Open Motion Dataset paper (Ettinger et al.,
"Large Scale Interactive Motion Forecasting for Autonomous Driving: The Waymo Open Motion
Dataset", ICCV 2021) and the official code (github.com/waymo-research/waymo-open-dataset:
waymo_open_dataset/metrics/motion_metrics_utils.cc and ops/motion_metrics_ops.cc); docs/METRICS.md
says how each is computed here. The ETL tests cross-check every output cell against the
official op.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Iterator

import numpy as np

from kraken.metrics.batch import MotionMetricsBatch
from kraken.metrics.boxes import box_corners, boxes_overlap, trajectory_headings
from kraken.metrics.config import CHALLENGE_CONFIG, MotionMetricsConfig, config_from_proto_bytes
from kraken.scene.codes import ObjectType

__all__ = [
    "TrajectoryType",
    "OUTPUT_OBJECT_TYPES",
    "MotionMetrics",
    "MotionMetricsAccumulator",
    "motion_metrics",
    "classify_trajectories",
    "precision_recall",
    "average_precision",
    "output_names",
]

# Track.ObjectType codes (scenario.proto), in the op's output order.
_VEHICLE, _PEDESTRIAN, _CYCLIST = ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST
OUTPUT_OBJECT_TYPES = (_VEHICLE, _PEDESTRIAN, _CYCLIST)
_TYPE_NAMES = {_VEHICLE: "TYPE_VEHICLE", _PEDESTRIAN: "TYPE_PEDESTRIAN", _CYCLIST: "TYPE_CYCLIST"}
# Which type buckets an object with several agents: UNSET 0 < OTHER 1 < VEHICLE 2 < PEDESTRIAN 3 < CYCLIST 4.
_TYPE_PRIORITY = np.array([0, 2, 3, 4, 1])  # indexed by ObjectType code 0..4
_TYPE_OF_PRIORITY = np.array([0, 4, 1, 2, 3])
_OUTPUT_INDEX = np.array([-1, 0, 1, 2, -1])  # ObjectType code -> output row


class TrajectoryType(enum.IntEnum):
    """MotionMetrics trajectory classes (motion_metrics_utils.h); mAP is averaged over them."""

    STATIONARY = 0
    STRAIGHT = 1
    STRAIGHT_LEFT = 2
    STRAIGHT_RIGHT = 3
    LEFT_U_TURN = 4
    LEFT_TURN = 5
    RIGHT_U_TURN = 6
    RIGHT_TURN = 7


_NUM_BUCKETS = len(TrajectoryType)
# Which class buckets a joint object: STATIONARY < STRAIGHT < STRAIGHT_RIGHT < STRAIGHT_LEFT
# < RIGHT_TURN < LEFT_TURN < LEFT_U_TURN < RIGHT_U_TURN (indexed by TrajectoryType).
_TRAJ_PRIORITY = np.array([0, 1, 3, 2, 6, 5, 7, 4])
_TRAJ_OF_PRIORITY = np.argsort(_TRAJ_PRIORITY)


def output_names(config: MotionMetricsConfig = CHALLENGE_CONFIG) -> tuple[str, ...]:
    """Breakdown names in output order, e.g. "TYPE_VEHICLE_5" (type x measurement step)."""
    return tuple(f"{_TYPE_NAMES[t]}_{s}" for t in OUTPUT_OBJECT_TYPES for s in config.measurement_steps)


@dataclasses.dataclass(frozen=True)
class MotionMetrics:
    """Metrics per (object type, measurement step) cell, in the op's layout.

    Arrays are float32 (BR,) with BR = 3 * len(config.step_configurations), cells ordered
    [VEHICLE, PEDESTRIAN, CYCLIST] x config step order (see `names`). A cell whose bucket was
    never created holds -1 in every value array and False in `valid`; a created bucket without
    measurements holds 0. Iterating yields the op's five outputs, so
    `min_ade, min_fde, miss_rate, overlap_rate, mean_ap = motion_metrics(...)` works as with the op.

    Attributes:
      names: str (BR,) breakdown names, "TYPE_VEHICLE_5" ...
      min_ade, min_fde, miss_rate, overlap_rate, mean_average_precision: the op's outputs.
      soft_mean_average_precision: soft mAP (the leaderboard's ranking metric; not output by the op).
      valid: bool (BR,) whether the cell was seen (an object of that type was scored).
      num_objects: int64 (BR,) objects (prediction groups) scored in the cell.
    """

    names: tuple[str, ...]
    min_ade: np.ndarray
    min_fde: np.ndarray
    miss_rate: np.ndarray
    overlap_rate: np.ndarray
    mean_average_precision: np.ndarray
    soft_mean_average_precision: np.ndarray
    valid: np.ndarray
    num_objects: np.ndarray

    OP_OUTPUTS = ("min_ade", "min_fde", "miss_rate", "overlap_rate", "mean_average_precision")
    ALL_OUTPUTS = OP_OUTPUTS + ("soft_mean_average_precision",)

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter(getattr(self, name) for name in self.OP_OUTPUTS)

    def as_dict(self) -> dict[str, dict[str, float]]:
        """{"TYPE_VEHICLE_5": {"min_ade": ..., ..., "valid": True}, ...}, plain Python values."""
        out = {}
        for i, name in enumerate(self.names):
            row = {k: float(getattr(self, k)[i]) for k in self.ALL_OUTPUTS}
            row["valid"] = bool(self.valid[i])
            out[name] = row
        return out


def precision_recall(confidence, is_tp, num_trajectories: int) -> tuple[np.ndarray, np.ndarray]:
    """The PR points of pooled samples, as the op stores them (float32).

    Samples are sorted by confidence, descending; on equal confidence false positives come first.

    Returns:
      (precision, recall), float32 (num_samples,) each.
    """
    confidence = np.asarray(confidence, np.float32)
    is_tp = np.asarray(is_tp, bool)
    order = np.lexsort((is_tp, -confidence))
    tp = np.cumsum(is_tp[order])
    k = np.arange(1, len(tp) + 1)
    precision = (tp / k).astype(np.float32)
    recall = (tp / max(num_trajectories, 1)).astype(np.float32)
    return precision, recall


def average_precision(confidence, is_tp, num_trajectories: int) -> float:
    """Area under the right-to-left running-max precision envelope (VOC all-points AP).

    0 for no samples. This is ComputeMeanAveragePrecision's integration, written vectorised: a
    PR point counts when its precision is strictly above every point to its right.
    """
    if len(confidence) == 0:
        return 0.0
    precision, recall = precision_recall(confidence, is_tp, num_trajectories)
    p = precision.astype(np.float64)
    r = recall.astype(np.float64)
    suffix_max = np.maximum.accumulate(p[::-1])[::-1]
    record = np.ones(len(p), bool)
    record[:-1] = p[:-1] > suffix_max[1:]
    pr, rr = p[record], r[record]
    previous_recall = np.concatenate([[0.0], rr[:-1]])
    return float(np.sum(pr * (rr - previous_recall)))


def classify_trajectories(gt: np.ndarray, valid: np.ndarray, current_step: int) -> np.ndarray:
    """Trajectory class of ground-truth tracks (ClassifyTrack, thresholds of March 2024).

    Args:
      gt: float (..., TG, 7) states [x, y, length, width, heading, vx, vy].
      valid: bool (..., TG).
      current_step: index of the current state, which must be valid.

    Returns:
      int64 (...,) TrajectoryType value, or -1 where the current state is invalid or no later
      state is valid.
    """
    gt = np.asarray(gt, np.float64)
    future = valid[..., current_step + 1 :]
    has_end = future.any(-1)
    last = current_step + future.shape[-1] - np.argmax(future[..., ::-1], axis=-1)
    ok = valid[..., current_step] & has_end
    start = gt[..., current_step, :]
    end = np.take_along_axis(gt, last[..., None, None], axis=-2)[..., 0, :]
    delta_x, delta_y = end[..., 0] - start[..., 0], end[..., 1] - start[..., 1]
    displacement = np.hypot(delta_x, delta_y)
    # The op wraps the heading change in float32.
    two_pi, pi = np.float32(2 * np.pi), np.float32(np.pi)
    diff = end[..., 4].astype(np.float32) - start[..., 4].astype(np.float32)
    wrapped = np.fmod(diff + pi, two_pi)
    wrapped = np.where(wrapped < 0, wrapped + two_pi, wrapped) - pi
    c, s = np.cos(start[..., 4]), np.sin(start[..., 4])
    dx = c * delta_x + s * delta_y
    dy = -s * delta_x + c * delta_y
    max_speed = np.maximum(np.hypot(start[..., 5], start[..., 6]), np.hypot(end[..., 5], end[..., 6]))

    out = np.where(
        dy < 0,
        np.where(dx < 0, TrajectoryType.RIGHT_U_TURN, TrajectoryType.RIGHT_TURN),
        np.where(dx < 0, TrajectoryType.LEFT_U_TURN, TrajectoryType.LEFT_TURN),
    )
    straight = np.where(
        np.abs(dy) < 2.5,
        TrajectoryType.STRAIGHT,
        np.where(dy < 0, TrajectoryType.STRAIGHT_RIGHT, TrajectoryType.STRAIGHT_LEFT),
    )
    out = np.where(np.abs(wrapped) < np.pi / 6, straight, out)
    out = np.where((max_speed < 2.0) & (displacement < 3.0), TrajectoryType.STATIONARY, out)
    return np.where(ok, out, -1).astype(np.int64)


def _merge_scenarios(pt, ps, gt, gv, idx, mask, ot, oid, sid):
    """Merges batch entries that share a scenario id into one entry, as the op does (the op's
    arrays in its argument order, scenario ids last; the merged arrays without them)."""
    unique, first, inverse = np.unique(sid, return_index=True, return_inverse=True)
    if len(unique) == len(sid):
        return pt, ps, gt, gv, idx, mask, ot, oid
    order = np.argsort(first)
    members = [np.flatnonzero(inverse == u) for u in order]
    A, M = gt.shape[1], pt.shape[1]
    A2, M2 = A * max(len(m) for m in members), M * max(len(m) for m in members)
    B2 = len(members)
    out_pt = np.zeros((B2, M2) + pt.shape[2:], pt.dtype)
    out_ps = np.zeros((B2, M2) + ps.shape[2:], ps.dtype)
    out_gt = np.zeros((B2, A2) + gt.shape[2:], gt.dtype)
    out_gv = np.zeros((B2, A2) + gv.shape[2:], bool)
    out_idx = np.zeros((B2, M2) + idx.shape[2:], np.int64)
    out_mask = np.zeros((B2, M2) + mask.shape[2:], bool)
    out_ot = np.zeros((B2, A2), np.int64)
    out_oid = np.full((B2, A2), -1, np.int64)
    for b2, entries in enumerate(members):
        for j, b in enumerate(entries):
            a0, m0 = j * A, j * M
            out_pt[b2, m0 : m0 + M] = pt[b]
            out_ps[b2, m0 : m0 + M] = ps[b]
            out_gt[b2, a0 : a0 + A] = gt[b]
            out_gv[b2, a0 : a0 + A] = gv[b]
            out_idx[b2, m0 : m0 + M] = idx[b] + a0
            out_mask[b2, m0 : m0 + M] = mask[b]
            out_ot[b2, a0 : a0 + A] = ot[b]
            out_oid[b2, a0 : a0 + A] = oid[b]
    return out_pt, out_ps, out_gt, out_gv, out_idx, out_mask, out_ot, out_oid


def _bounds(box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds of boxes [..., 5] (x, y, heading, length, width): (lo, hi), [..., 2] each."""
    c, s = np.abs(np.cos(box[..., 2])), np.abs(np.sin(box[..., 2]))
    hl, hw = 0.5 * np.abs(box[..., 3]), 0.5 * np.abs(box[..., 4])
    extent = np.stack([c * hl + s * hw, s * hl + c * hw], axis=-1)
    return box[..., :2] - extent, box[..., :2] + extent


class MotionMetricsAccumulator:
    """Streams batches into pooled (micro-averaged) motion metrics; `motion_metrics` is one update.

    Pooling is over all objects of all batches per (object type, measurement step), as the op's
    pooling within one call: scoring a dataset batch by batch gives the same numbers as one call.

    Args:
      config: a MotionMetricsConfig, or serialized MotionMetricsConfig proto bytes (what the
        op takes); default CHALLENGE_CONFIG.
    """

    # Box pairs tested per chunk in the overlap check; bounds peak memory (~100 bytes a pair).
    OVERLAP_PAIRS_PER_CHUNK = 1 << 21

    def __init__(self, config: MotionMetricsConfig | bytes | None = None):
        if config is None:
            config = CHALLENGE_CONFIG
        elif isinstance(config, (bytes, bytearray)):
            config = config_from_proto_bytes(config)
        elif not isinstance(config, MotionMetricsConfig):
            raise ValueError(
                f"config should be a MotionMetricsConfig or serialized MotionMetricsConfig bytes, got {type(config).__name__}"
            )
        self.config = config
        num_steps = len(config.step_configurations)
        self._seen = np.zeros(3, bool)
        self._objects = np.zeros((3, num_steps), np.int64)
        # [min_ade, min_fde, miss_rate, overlap_rate] x type x step
        self._sum = np.zeros((4, 3, num_steps))
        self._count = np.zeros((4, 3, num_steps), np.int64)
        self._num_trajectories = np.zeros(3 * num_steps * _NUM_BUCKETS, np.int64)
        self._samples: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {"hard": [], "soft": []}

    def update(self, *arguments, **keywords) -> None:
        """Adds one batch, with the op's arguments as `MotionMetricsBatch.from_arguments` takes them
        after the config (see `motion_metrics`)."""
        self.add(MotionMetricsBatch.from_arguments(self.config, *arguments, **keywords))

    def add(self, batch: MotionMetricsBatch) -> None:
        """Adds one batch (MotionMetricsBatch.validate is the caller's: its factory runs it)."""
        if batch.prediction_trajectory.shape[2] == 0:
            return  # no joint predictions: the op stops each scenario before creating a bucket
        groups = self._scored_groups(*_merge_scenarios(*batch.arguments().values()))
        if groups is not None:
            self._measure(*groups)

    def _scored_groups(self, pt, ps, gt, gv, idx, mask, ot, oid):
        """The prediction groups to score, each with its agents, object type row and arrays; None if none."""
        gb, gm = np.nonzero(mask.any(-1))  # groups with no masked slot are skipped
        if len(gb) == 0:
            return None
        am = mask[gb, gm]  # [G, N]
        ai = np.where(am, idx[gb, gm], 0)
        # An index at an agent with no valid step has no track; the op's id -> track lookup then
        # defaults to track 0, the first agent with a valid step.
        has_track = gv.any(-1)
        lost = am & ~has_track[gb[:, None], ai]
        if lost.any():
            first_track = np.argmax(has_track, axis=1)
            no_tracks = ~has_track.any(1)
            if no_tracks[gb[lost.any(1)]].any():
                raise ValueError(
                    "ground_truth_is_valid should have a valid step for at least one agent of each scenario "
                    "with predictions, got none"
                )
            ai = np.where(lost, first_track[gb][:, None], ai)
        # Unlike the proto path, the op accepts one object twice in a group (no abort): it is
        # scored as a joint prediction of the object with itself, and so is it here.
        ids = np.where(am, oid[gb[:, None], ai], -1)
        types = ot[gb[:, None], ai]
        bad = am & ((types < 0) | (types > 4))
        if bad.any():
            g, n = np.argwhere(bad)[0]
            raise ValueError(
                f"object_type should be a Track.ObjectType code in 0..4 for predicted agents, got {int(types[g, n])} "
                f"for agent {int(ai[g, n])} of scenario {int(gb[g])}"
            )
        group_type = _TYPE_OF_PRIORITY[np.where(am, _TYPE_PRIORITY[np.clip(types, 0, 4)], 0).max(1)]
        row = _OUTPUT_INDEX[group_type]
        keep = row >= 0  # OTHER and UNSET objects are computed by the op but never output
        if not keep.any():
            return None
        return pt, ps, gt, gv, oid, gb[keep], gm[keep], am[keep], ai[keep], ids[keep], row[keep]

    def _measure(self, pt, ps, gt, gv, oid, gb, gm, am, ai, ids, row) -> None:
        """Adds the scored groups' errors, overlaps and mAP samples to the pooled sums.

        Args:
          pt, ps, gt, gv, oid: the batch's arrays, scenarios merged.
          gb, gm: int (G,) scenario and group of each scored group.
          am: bool (G, N) used slots; ai: int (G, N) their agents; ids: int64 (G, N) object ids.
          row: int (G,) output row (object type) of each group.
        """
        cfg = self.config
        P, c = cfg.num_prediction_steps, cfg.current_step
        K = pt.shape[2]
        self._seen[np.unique(row)] = True
        np.add.at(self._objects, (row,), 1)

        g64 = gt[gb[:, None], ai].astype(np.float64)  # [G, N, TG, 7]
        vg = gv[gb[:, None], ai] & am[..., None]
        tsteps = cfg.track_step(np.arange(P))
        gp, vp = g64[:, :, tsteps], vg[:, :, tsteps]  # [G, N, P, ...]
        Kc = min(K, cfg.max_predictions)
        pred = pt[gb, gm, :Kc].astype(np.float64)  # [G, Kc, N, P, 2]
        scores = ps[gb, gm]  # [G, K]
        num_agents = am.sum(1)
        dist = np.hypot(pred[..., 0] - gp[:, None, :, :, 0], pred[..., 1] - gp[:, None, :, :, 1])

        speed = np.hypot(g64[:, :, c, 5], g64[:, :, c, 6])
        lo, hi = cfg.speed_lower_bound, cfg.speed_upper_bound
        scale = np.where(
            speed < lo,
            cfg.speed_scale_lower,
            np.where(
                speed > hi,
                cfg.speed_scale_upper,
                cfg.speed_scale_lower + (cfg.speed_scale_upper - cfg.speed_scale_lower) * (speed - lo) / (hi - lo),
            ),
        )

        # Overlap uses the most confident of the first K modes, after normalising over all modes.
        total = scores.astype(np.float64).sum(1, keepdims=True)
        weights = np.where(total != 0, scores / np.where(total != 0, total, 1.0), 1.0 / K)
        chosen = np.argmax(weights[:, :Kc], axis=1)
        first_overlap = self._first_overlap(
            pt[gb, gm, chosen].astype(np.float64), am, ids, g64, gb, gt, gv, oid, max(cfg.measurement_steps) + 1
        )

        traj = classify_trajectories(g64, vg, c)  # [G, N]
        has_type = am & (traj >= 0)
        bucket = _TRAJ_OF_PRIORITY[np.where(has_type, _TRAJ_PRIORITY[np.maximum(traj, 0)], 0).max(1)]
        bucket = np.where(bucket == TrajectoryType.RIGHT_U_TURN, TrajectoryType.RIGHT_TURN, bucket)
        bucket = np.where(has_type.any(1), bucket, -1)
        order = np.argsort(-scores[:, :Kc], axis=1, kind="stable")
        conf_sorted = np.take_along_axis(scores[:, :Kc], order, axis=1)

        for j, step in enumerate(cfg.step_configurations):
            self._add_step(
                j, step, row, am, num_agents, pred, gp, vp, dist, scale, first_overlap, bucket, order, conf_sorted
            )

    def _add_step(
        self, j, step, row, am, num_agents, pred, gp, vp, dist, scale, first_overlap, bucket, order, conf_sorted
    ) -> None:
        """The sums and mAP samples of measurement step `j` (config.step_configurations[j]) of the groups."""
        s = step.measurement_step
        num_steps = len(self.config.step_configurations)
        # minADE: valid steps 0..s per agent; every agent needs one.
        w = vp[:, :, : s + 1]
        cnt = w.sum(-1)
        ade_ok = np.all(~am | (cnt > 0), axis=1)
        agent_ade = (dist[..., : s + 1] * w[:, None]).sum(-1) / np.maximum(cnt, 1)[:, None]
        ade = (agent_ade * am[:, None]).sum(-1) / num_agents[:, None]
        self._add(0, row, j, ade.min(1), ade_ok)
        # minFDE, miss rate and mAP need every agent valid at s.
        measured = np.all(~am | vp[:, :, s], axis=1)
        fde = (dist[..., s] * am[:, None]).sum(-1) / num_agents[:, None]
        self._add(1, row, j, fde.min(1), measured)
        dx = pred[:, :, :, s, 0] - gp[:, None, :, s, 0]
        dy = pred[:, :, :, s, 1] - gp[:, None, :, s, 1]
        h = gp[:, None, :, s, 4]
        cos_h, sin_h = np.cos(h), np.sin(h)
        lon = cos_h * dx + sin_h * dy
        lat = -sin_h * dx + cos_h * dy
        agent_miss = (np.abs(lat) > step.lateral_miss_threshold * scale[:, None]) | (
            np.abs(lon) > step.longitudinal_miss_threshold * scale[:, None]
        )
        tp = np.all(~am[:, None] | ~agent_miss, axis=2)  # [G, Kc]
        self._add(2, row, j, np.where(tp.any(1), 0.0, 1.0), measured)
        self._add(3, row, j, (first_overlap <= s).astype(np.float64), np.ones(len(row), bool))
        # mAP samples: the first K modes by index, in descending confidence.
        scored = measured & (bucket >= 0)
        key = (row * num_steps + j) * _NUM_BUCKETS + bucket
        np.add.at(self._num_trajectories, key[scored], 1)
        tp_sorted = np.take_along_axis(tp, order, axis=1)[scored]
        first = tp_sorted & (np.cumsum(tp_sorted, axis=1) == 1)
        keys = np.broadcast_to(key[scored][:, None], tp_sorted.shape)
        conf = conf_sorted[scored]
        self._samples["hard"].append((keys.ravel(), conf.ravel(), first.ravel()))
        soft = ~tp_sorted | first  # later matches are dropped, not counted as false positives
        self._samples["soft"].append((keys[soft], conf[soft], first[soft]))

    def _add(self, metric: int, row: np.ndarray, step: int, value: np.ndarray, ok: np.ndarray) -> None:
        np.add.at(self._sum[metric], (row[ok], step), value[ok])
        np.add.at(self._count[metric], (row[ok], step), 1)

    def _first_overlap(self, traj, am, ids, g64, gb, gt, gv, oid, num_steps: int) -> np.ndarray:
        """First prediction index (< num_steps) at which a predicted box overlaps another track's box.

        Args:
          traj: float64 [G, N, P, 2] the selected mode's points.
          am: bool [G, N] used slots; ids: int64 [G, N] their object ids.
          g64: float64 [G, N, TG, 7] the agents' ground truth (box sizes).
          gb: int [G] scenario of each group; gt, gv, oid: the batch arrays.

        Returns:
          int64 [G], num_steps where nothing overlaps.
        """
        cfg = self.config
        G, N, P = traj.shape[:3]
        first = np.full(G, num_steps, np.int64)
        if P < 2:
            return first  # a trajectory of one point has an empty polygon
        tsteps = cfg.track_step(np.arange(num_steps))
        c = cfg.current_step
        heading = trajectory_headings(traj)[:, :, :num_steps]
        size = g64[:, :, tsteps]
        pred = np.stack([traj[:, :, :num_steps, 0], traj[:, :, :num_steps, 1], heading, size[..., 2], size[..., 3]], -1)
        pred_lo, pred_hi = _bounds(pred)  # [G, N, S, 2]
        # Every other track's box, once per scenario: [B, A, S, 5] (x, y, heading, length, width).
        other = gt[:, :, tsteps][..., [0, 1, 4, 2, 3]].astype(np.float64)
        other_lo, other_hi = _bounds(other)
        present = gv[:, :, tsteps] & gv[:, :, c : c + 1]  # the test set: valid now and at the step
        A = gt.shape[1]
        chunk = max(1, self.OVERLAP_PAIRS_PER_CHUNK // max(1, N * A * num_steps))
        for start in range(0, G, chunk):
            sl = slice(start, start + chunk)
            b = gb[sl]
            cand = (
                am[sl][:, :, None, None]
                & (oid[b][:, None, :] != ids[sl][:, :, None])[..., None]
                & present[b][:, None]
                & np.all(pred_lo[sl][:, :, None] <= other_hi[b][:, None], axis=-1)
                & np.all(other_lo[b][:, None] <= pred_hi[sl][:, :, None], axis=-1)
            )  # [g, N, A, S]; the op's closed bounding-box test before the area test
            gi, ni, aj, si = np.nonzero(cand)
            if len(gi) == 0:
                continue
            p, o = pred[start + gi, ni, si], other[b[gi], aj, si]
            hit = boxes_overlap(box_corners(*p.T), box_corners(*o.T))
            np.minimum.at(first, start + gi[hit], si[hit])
        return first

    def _bucket_samples(self, kind: str):
        """(key, confidences, is_tp) of each (type row, step, trajectory bucket) with mAP samples."""
        parts = self._samples[kind]
        keys = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, np.int64)
        conf = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0, np.float32)
        tp = np.concatenate([p[2] for p in parts]) if parts else np.zeros(0, bool)
        order = np.argsort(keys, kind="stable")
        keys, conf, tp = keys[order], conf[order], tp[order]
        bounds = np.flatnonzero(np.diff(keys)) + 1
        for lo, hi in zip(np.concatenate([[0], bounds]), np.concatenate([bounds, [len(keys)]])):
            if hi > lo:
                yield int(keys[lo]), conf[lo:hi], tp[lo:hi]

    def bucket_report(self) -> list[dict]:
        """Where mAP comes from: one row per (type, step, trajectory bucket) that has samples.

        Each row has the bucket's AP and its `hit_share`, the share of its trajectories whose
        modes hold a hit: the AP these trajectories would get if every agent's hitting mode
        outranked every false positive of the bucket. AP well below hit_share is a ranking
        problem (the confidences); a low hit_share is a trajectory problem. A cell's mAP is the
        plain mean of its buckets' APs, so a bucket of seven agents weighs as much as one of two
        hundred.
        """
        num_steps = len(self.config.step_configurations)
        rows = []
        for key, conf, tp in self._bucket_samples("hard"):
            cell, bucket = divmod(key, _NUM_BUCKETS)
            row, j = divmod(cell, num_steps)
            n = int(self._num_trajectories[key])
            rows.append(
                {
                    "type": _TYPE_NAMES[OUTPUT_OBJECT_TYPES[row]],
                    "measurement_step": self.config.step_configurations[j].measurement_step,
                    "bucket": TrajectoryType(bucket).name,
                    "trajectories": n,
                    "hits": int(tp.sum()),
                    "hit_share": float(tp.sum() / n) if n else 0.0,
                    "average_precision": average_precision(conf, tp, n),
                }
            )
        return rows

    def result(self) -> MotionMetrics:
        """The pooled metrics so far, in the op's layout plus soft mAP."""
        cfg = self.config
        num_steps = len(cfg.step_configurations)
        means = np.where(self._count > 0, self._sum / np.maximum(self._count, 1), 0.0)
        maps = {}
        for kind in self._samples:
            ap_sum = np.zeros(3 * num_steps)
            ap_count = np.zeros(3 * num_steps)
            for key, conf, tp in self._bucket_samples(kind):
                ap_sum[key // _NUM_BUCKETS] += average_precision(conf, tp, int(self._num_trajectories[key]))
                ap_count[key // _NUM_BUCKETS] += 1
            maps[kind] = np.where(ap_count > 0, ap_sum / np.maximum(ap_count, 1), 0.0).reshape(3, num_steps)
        seen = np.repeat(self._seen, num_steps)

        def cells(values: np.ndarray) -> np.ndarray:
            return np.where(seen, values.reshape(-1), -1.0).astype(np.float32)

        return MotionMetrics(
            names=output_names(cfg),
            min_ade=cells(means[0]),
            min_fde=cells(means[1]),
            miss_rate=cells(means[2]),
            overlap_rate=cells(means[3]),
            mean_average_precision=cells(maps["hard"]),
            soft_mean_average_precision=cells(maps["soft"]),
            valid=seen,
            num_objects=self._objects.reshape(-1).copy(),
        )


def motion_metrics(
    prediction_trajectory,
    prediction_score,
    ground_truth_trajectory,
    ground_truth_is_valid,
    prediction_ground_truth_indices,
    prediction_ground_truth_indices_mask,
    object_type,
    config: MotionMetricsConfig | bytes | None = None,
    object_id=None,
    scenario_id=None,
) -> MotionMetrics:
    """Waymo motion metrics of one batch; a NumPy drop-in for `py_metrics_ops.motion_metrics`.

    Same argument names, order, shapes and meaning as the op (B scenarios, M prediction groups,
    K modes, N agents per group, A ground-truth agents, P = 16 points, TG = 91 steps). Marginal
    (motion) prediction is N = 1; joint (interaction) prediction is M = 1, N = 2.

    Args:
      prediction_trajectory: float32 [B, M, K, N, P, 2] x, y at track steps 15, 20, ..., 90.
      prediction_score: float32 [B, M, K] one confidence per mode (not normalised).
      ground_truth_trajectory: float32 [B, A, TG, 7] [x, y, length, width, heading, vx, vy].
      ground_truth_is_valid: bool [B, A, TG].
      prediction_ground_truth_indices: int64 [B, M, N] indices into A.
      prediction_ground_truth_indices_mask: bool [B, M, N] which slots are used; a group with
        no used slot is skipped.
      object_type: int64 [B, A] Track.ObjectType codes (checked for the predicted agents only).
      config: MotionMetricsConfig, or its serialized proto bytes as the op takes; default the
        challenge config.
      object_id: int64 [B, A]; default tile(range(A)).
      scenario_id: str or bytes [B]; entries sharing an id are merged into one scenario.

    Returns:
      MotionMetrics: float32 (BR,) arrays in the op's layout, soft mAP and a validity mask.
      Unpacks as the op's 5-tuple.

    Raises:
      ValueError: wherever the op would abort the process: wrong shapes (P or TG not matching
        the config), indices out of range, an object type outside 0..4, one object twice in a
        group, or an invalid config.
    """
    acc = MotionMetricsAccumulator(config)
    acc.update(
        prediction_trajectory,
        prediction_score,
        ground_truth_trajectory,
        ground_truth_is_valid,
        prediction_ground_truth_indices,
        prediction_ground_truth_indices_mask,
        object_type,
        object_id=object_id,
        scenario_id=scenario_id,
    )
    return acc.result()
