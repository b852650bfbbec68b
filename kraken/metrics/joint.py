"""Pairwise joint prediction from marginal predictions (the paper's "Pairwise joint prediction").

For a pair of agents with K modes each: the K*K combinations with probability p1 * p2 (the
agents taken as independent); a collision filter drops the combinations whose two
trajectories collide; Greedy Mode Processing runs on the composite trajectory (two
combinations coincide when both agents' modes coincide, each in its own hit window); the
`num_modes` most probable survivors are the joint modes, one shared probability each.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Iterator

import numpy as np

from kraken.errors import UserError
from kraken.metrics.batch import MotionMetricsBatch
from kraken.metrics.boxes import box_corners, boxes_overlap, trajectory_headings
from kraken.metrics.config import CHALLENGE_CONFIG, MotionMetricsConfig
from kraken.metrics.gmp import GmpTypeConfig, coincidence_matrix, greedy_merge, op_points
from kraken.metrics.ground_truth import NUM_TRACK_STEPS, current_speed, op_ground_truth

__all__ = [
    "CollisionCriterion",
    "JointConfig",
    "JointPredictions",
    "collisions",
    "joint_modes",
    "joint_predictions",
    "joint_batches",
    "joint_config_to_dict",
    "joint_config_from_dict",
]


class CollisionCriterion(str, enum.Enum):
    """When two trajectories "collide"."""

    NONE = "none"  # no filter
    BOXES = "boxes"  # oriented boxes (agents' sizes times box_scale, heading along the path) overlap at a step
    DISTANCE = "distance"  # centres closer than `distance` metres at a step


@dataclasses.dataclass(frozen=True)
class JointConfig:
    """Settings of the pairwise joint prediction.

    Attributes:
      collision: the collision criterion.
      box_scale: factor on the boxes' length and width (BOXES); < 1 tolerates near misses.
      distance: centre distance in metres (DISTANCE).
      every: test every `every`-th future step (1 = all 80 steps at 10 Hz of a prediction
        file, or all 16 points of the op layout).
      gmp: GMP on the composite trajectory (threshold 0 disables it).
      num_modes: joint modes kept.
      renormalize: rescale the kept modes' probabilities to sum to 1 (default: the raw joint
        probability mass, comparable across scenes as mAP needs).
    """

    collision: CollisionCriterion = CollisionCriterion.BOXES
    box_scale: float = 1.0
    distance: float = 2.0
    every: int = 1
    gmp: GmpTypeConfig = GmpTypeConfig()
    num_modes: int = 6
    renormalize: bool = False
    metrics: MotionMetricsConfig = CHALLENGE_CONFIG

    def __post_init__(self) -> None:
        object.__setattr__(self, "collision", CollisionCriterion(self.collision))
        if isinstance(self.gmp, dict):
            object.__setattr__(self, "gmp", GmpTypeConfig(**self.gmp))
        if self.every < 1 or self.num_modes < 1:
            raise ValueError(f"every and num_modes should be >= 1, got {self.every} and {self.num_modes}")


def joint_config_to_dict(config: JointConfig) -> dict:
    return {
        "collision": config.collision.value,
        "box_scale": config.box_scale,
        "distance": config.distance,
        "every": config.every,
        "num_modes": config.num_modes,
        "renormalize": config.renormalize,
        "gmp": {
            "criterion": config.gmp.criterion.value,
            "threshold": config.gmp.threshold,
            "elimination": config.gmp.elimination.value,
        },
    }


def joint_config_from_dict(data: dict) -> JointConfig:
    known = {f.name for f in dataclasses.fields(JointConfig)} - {"metrics"}
    extra = set(data) - known
    if extra:
        raise ValueError(f"joint config: unknown keys {sorted(extra)} (known: {sorted(known)})")
    return JointConfig(**data)


def collisions(traj1, traj2, size1, size2, config: JointConfig = JointConfig()) -> np.ndarray:
    """Which mode combinations collide.

    Args:
      traj1, traj2: float (R, K, T, 2) the two agents' modes.
      size1, size2: float (R, 2) length, width of each agent.

    Returns:
      bool (R, K, K), [r, i, j] true when agent 1's mode i and agent 2's mode j collide.
    """
    traj1 = np.asarray(traj1, np.float64)[:, :, :: config.every]
    traj2 = np.asarray(traj2, np.float64)[:, :, :: config.every]
    R, K, T, _ = traj1.shape
    K2 = traj2.shape[1]
    if config.collision is CollisionCriterion.NONE:
        return np.zeros((R, K, K2), bool)
    if config.collision is CollisionCriterion.DISTANCE:
        d = np.hypot(*(traj1[:, :, None] - traj2[:, None]).transpose(4, 0, 1, 2, 3))  # [R, K, K2, T]
        return (d < config.distance).any(-1)
    full1 = np.asarray(traj1, np.float64)
    full2 = np.asarray(traj2, np.float64)
    h1, h2 = trajectory_headings(full1), trajectory_headings(full2)
    size1 = np.asarray(size1, np.float64) * config.box_scale
    size2 = np.asarray(size2, np.float64) * config.box_scale

    def corners(traj, h, size):
        return box_corners(traj[..., 0], traj[..., 1], h, size[:, None, None, 0], size[:, None, None, 1])  # [R,K,T,4,2]

    c1, c2 = corners(full1, h1, size1), corners(full2, h2, size2)
    out = np.zeros((R, K, K2), bool)
    for i in range(K):  # K x [R, K2, T] box pairs at a time
        out[:, i] = boxes_overlap(np.broadcast_to(c1[:, i, None], c2.shape), c2).any(-1)
    return out


def joint_modes(
    traj1,
    prob1,
    traj2,
    prob2,
    size1,
    size2,
    speed1,
    speed2,
    config: JointConfig = JointConfig(),
    heading1=None,
    heading2=None,
):
    """Joint modes of R agent pairs.

    Args:
      traj1, traj2: float (R, K, T, 2), T = 80 (every track step) or 16 (op points).
      prob1, prob2: float (R, K) marginal mode probabilities.
      size1, size2: float (R, 2) length, width (collision boxes).
      speed1, speed2: float (R,) current speeds (GMP hit windows).
      heading1, heading2: float (R,) current headings in the trajectories' frame: the GMP
        windows of modes that do not move are oriented along them (None: the frame's x axis).

    Returns:
      (traj float64 (R, J, 2, T, 2), prob float64 (R, J), valid bool (R, J), combo int64
      (R, J, 2)) with J = config.num_modes, modes by decreasing probability. combo holds the
      marginal modes (i, j) of the leader of each joint mode. When fewer than J combinations
      survive, the slots are filled with the most probable eliminated combinations (colliding
      ones last) at probability 0 and valid False.
    """
    t1, t2 = np.asarray(traj1, np.float64), np.asarray(traj2, np.float64)
    p1, p2 = np.asarray(prob1, np.float64), np.asarray(prob2, np.float64)
    R, K, T, _ = t1.shape
    K2 = t2.shape[1]
    J = config.num_modes
    ii, jj = np.meshgrid(np.arange(K), np.arange(K2), indexing="ij")
    ii, jj = ii.reshape(-1), jj.reshape(-1)  # combination c = (ii[c], jj[c])
    C = K * K2
    prob = (p1[:, :, None] * p2[:, None, :]).reshape(R, C)
    collide = collisions(t1, t2, size1, size2, config).reshape(R, C)
    composite = np.stack([t1[:, ii], t2[:, jj]], axis=2)  # [R, C, 2, T, 2]
    ok = ~collide
    none_ok = ~ok.any(1)
    ok[none_ok] = True  # every combination collides: keep them all rather than nothing
    p_in = np.where(ok, prob, 0.0)
    if config.gmp.threshold > 0:
        pts1 = op_points(t1, config.metrics)
        pts2 = op_points(t2, config.metrics)
        c1 = coincidence_matrix(pts1, speed1, config.gmp, config.metrics, heading1)  # [R, K, K]
        c2 = coincidence_matrix(pts2, speed2, config.gmp, config.metrics, heading2)
        coincide = c1[:, ii][:, :, ii] & c2[:, jj][:, :, jj]  # [R, C, C]
        coincide &= ok[:, None, :] & ok[:, :, None]
        new_x, new_p, alive = greedy_merge(composite, p_in, coincide, config.gmp.elimination)
        alive &= ok
    else:
        new_x, new_p, alive = composite, p_in, ok.copy()
    # Rank: survivors by probability, then eliminated non-colliding, then colliding (by raw p).
    key = np.where(alive, 2.0 + new_p, np.where(ok, 1.0, 0.0) + prob * 1e-3)
    order = np.argsort(-key, axis=1, kind="stable")[:, :J]
    r = np.arange(R)[:, None]
    out_x = new_x[r, order]
    valid = alive[r, order]
    out_p = np.where(valid, new_p[r, order], 0.0)
    if config.renormalize:
        out_p = out_p / np.maximum(out_p.sum(1, keepdims=True), 1e-12)
    combo = np.stack([ii[order], jj[order]], axis=-1)
    return out_x, out_p, valid, combo


@dataclasses.dataclass(frozen=True)
class JointPredictions:
    """Joint modes of one agent pair per scenario (the interaction challenge's unit).

    Attributes:
      scenario_ids: tuple of S strings (of the source prediction file).
      scenario_index: int32 (Q,) one row per pair.
      object_id: int32 (Q, 2), object_type int8 (Q, 2).
      origin: float64 (S, 2) scene-frame origins (global frame).
      trajectory: float32 (Q, J, 2, T, 2) scene frame.
      probability: float32 (Q, J) one shared probability per joint mode.
      valid: bool (Q, J) False for filler modes.
    """

    scenario_ids: tuple
    scenario_index: np.ndarray
    object_id: np.ndarray
    object_type: np.ndarray
    origin: np.ndarray
    trajectory: np.ndarray
    probability: np.ndarray
    valid: np.ndarray
    model: dict = dataclasses.field(default_factory=dict)


def joint_predictions(
    predictions, ground_truth: dict, config: JointConfig = JointConfig(), require_pair: bool = False
) -> JointPredictions:
    """Joint modes for the objects_of_interest pair of each scenario of a marginal prediction file.

    Sizes and current speeds come from the ground truth's current step. A scenario whose
    objects_of_interest are not exactly two agents is skipped.

    Raises:
      ValueError: with require_pair, a scenario without a pair, or a pair agent without predictions.
    """
    c = config.metrics.current_step
    sel, meta = [], []
    for s, sid in enumerate(predictions.scenario_ids):
        gt = ground_truth.get(sid)
        pair = np.asarray(gt.objects_of_interest if gt is not None else [], np.int64)
        if len(pair) != 2:
            if require_pair:
                raise UserError(f"scenario {sid}: objects_of_interest should be 2 agents, got {pair.tolist()}")
            continue
        rows = np.flatnonzero(predictions.scenario_index == s)
        lookup = {int(o): int(r) for o, r in zip(predictions.object_id[rows], rows)}
        missing = [int(o) for o in pair if int(o) not in lookup]
        if missing:
            if require_pair:
                raise UserError(f"scenario {sid}: no predictions for interacting agents {missing}")
            continue
        g = gt.rows(pair)
        size = gt.trajectory[g, c, 2:4]
        sel.append((lookup[int(pair[0])], lookup[int(pair[1])]))
        meta.append((s, size, current_speed(gt, pair)))
    if not sel:
        Q = 0
        T = predictions.trajectory.shape[2]
        return JointPredictions(
            tuple(predictions.scenario_ids),
            np.zeros(0, np.int32),
            np.zeros((0, 2), np.int32),
            np.zeros((0, 2), np.int8),
            predictions.origin,
            np.zeros((Q, config.num_modes, 2, T, 2), np.float32),
            np.zeros((Q, config.num_modes), np.float32),
            np.zeros((Q, config.num_modes), bool),
            dict(predictions.model),
        )
    a, b = np.array(sel).T
    size = np.array([m[1] for m in meta])  # [Q, 2(agent), 2]
    speed = np.array([m[2] for m in meta])  # [Q, 2]
    traj, prob, valid, _ = joint_modes(
        predictions.trajectory[a],
        predictions.probability[a],
        predictions.trajectory[b],
        predictions.probability[b],
        size[:, 0],
        size[:, 1],
        speed[:, 0],
        speed[:, 1],
        config,
        predictions.heading[a],
        predictions.heading[b],
    )
    return JointPredictions(
        scenario_ids=tuple(predictions.scenario_ids),
        scenario_index=np.array([m[0] for m in meta], np.int32),
        object_id=np.stack([predictions.object_id[a], predictions.object_id[b]], 1).astype(np.int32),
        object_type=np.stack([predictions.object_type[a], predictions.object_type[b]], 1).astype(np.int8),
        origin=predictions.origin,
        trajectory=traj.astype(np.float32),
        probability=prob.astype(np.float32),
        valid=valid,
        model=dict(predictions.model),
    )


def joint_batches(
    jp: JointPredictions, ground_truth: dict, config: MotionMetricsConfig = CHALLENGE_CONFIG, batch_scenarios: int = 64
) -> Iterator[MotionMetricsBatch]:
    """The op's arguments for joint scoring (M = 1, N = 2), batch by batch."""
    Q = len(jp.scenario_index)
    points = op_points(jp.trajectory, config) if Q else jp.trajectory  # [Q, J, 2, 16, 2]
    for lo in range(0, Q, batch_scenarios):
        rows = np.arange(lo, min(Q, lo + batch_scenarios))
        gts = [ground_truth[jp.scenario_ids[jp.scenario_index[q]]] for q in rows]
        B, A = len(rows), max(len(g.object_id) for g in gts)
        out = MotionMetricsBatch(
            prediction_trajectory=points[rows][:, None].astype(np.float32),  # [B, 1, J, 2, 16, 2]
            prediction_score=jp.probability[rows][:, None].astype(np.float32),
            ground_truth_trajectory=np.full((B, A, NUM_TRACK_STEPS, 7), -1.0, np.float32),
            ground_truth_is_valid=np.zeros((B, A, NUM_TRACK_STEPS), bool),
            prediction_ground_truth_indices=np.zeros((B, 1, 2), np.int64),
            prediction_ground_truth_indices_mask=np.ones((B, 1, 2), bool),
            object_type=np.full((B, A), -1, np.int64),
            object_id=np.full((B, A), -1, np.int64),
            scenario_id=np.array([g.scenario_id for g in gts]),
        )
        for b, (q, gt) in enumerate(zip(rows, gts)):
            a = len(gt.object_id)
            out.ground_truth_trajectory[b, :a], out.ground_truth_is_valid[b, :a] = op_ground_truth(
                gt, jp.origin[jp.scenario_index[q]]
            )
            out.object_type[b, :a] = gt.object_type
            out.object_id[b, :a] = gt.object_id
            out.object_id[b, a:] = -1 - np.arange(A - a)
            out.prediction_ground_truth_indices[b, 0] = gt.rows(jp.object_id[q])
        out.validate(config)
        yield out
