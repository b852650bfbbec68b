"""Greedy Mode Processing: merge coinciding modes of marginal predictions, thresholds in Waymo hit windows."""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

from kraken.geometry import to_frame
from kraken.metrics.boxes import average_angle, trajectory_headings
from kraken.metrics.config import CHALLENGE_CONFIG, MotionMetricsConfig
from kraken.scene.codes import ObjectType

__all__ = [
    "Criterion",
    "Elimination",
    "GmpTypeConfig",
    "GmpConfig",
    "STILL_STEP_M",
    "mode_headings",
    "coincidence_matrix",
    "greedy_mode_processing",
    "greedy_merge",
    "op_points",
]

# A mode whose point moves less than this (m) between consecutive op points (0.5 s) has no
# direction of its own there.
STILL_STEP_M = 0.05


class Criterion(str, enum.Enum):
    """Which points must coincide: the final one, or those at every measurement step (AND)."""

    FINAL = "final"
    ALL_STEPS = "all_steps"


class Elimination(str, enum.Enum):
    """What a bunch of coinciding modes becomes; the survivor takes the bunch's probability."""

    KEEP_MOST_PROBABLE = "keep_most_probable"
    AVERAGE = "average"
    WEIGHTED_AVERAGE = "weighted_average"


@dataclasses.dataclass(frozen=True)
class GmpTypeConfig:
    """GMP settings for one object type.

    Attributes:
      criterion: which points are compared.
      threshold: window size in units of the Waymo hit window at that step (1.0 = two modes
        coincide when one would be a hit if the other were the ground truth); 0 disables GMP.
      elimination: how a bunch is reduced to its survivor.
    """

    criterion: Criterion = Criterion.FINAL
    threshold: float = 1.0
    elimination: Elimination = Elimination.KEEP_MOST_PROBABLE

    def __post_init__(self) -> None:
        object.__setattr__(self, "criterion", Criterion(self.criterion))
        object.__setattr__(self, "elimination", Elimination(self.elimination))
        if not self.threshold >= 0:
            raise ValueError(f"threshold should be >= 0 (hit-window units), got {self.threshold}")


@dataclasses.dataclass(frozen=True)
class GmpConfig:
    """GMP settings per object type (Track.ObjectType 1, 2, 3); other types are left unchanged.

    Attributes:
      vehicle, pedestrian, cyclist: the settings of each type.
      metrics: the config whose hit windows (thresholds, speed scaling, steps) define the units.
    """

    vehicle: GmpTypeConfig = GmpTypeConfig()
    pedestrian: GmpTypeConfig = GmpTypeConfig()
    cyclist: GmpTypeConfig = GmpTypeConfig()
    metrics: MotionMetricsConfig = CHALLENGE_CONFIG

    def for_type(self, object_type: int) -> GmpTypeConfig | None:
        return {
            ObjectType.VEHICLE: self.vehicle,
            ObjectType.PEDESTRIAN: self.pedestrian,
            ObjectType.CYCLIST: self.cyclist,
        }.get(int(object_type))


def mode_headings(traj: np.ndarray, agent_heading=None, still_step_m: float = STILL_STEP_M) -> np.ndarray:
    """Heading of each point of each mode, for orienting GMP windows.

    The op's rule (`trajectory_headings`) where the mode moves; where a segment between
    consecutive points is shorter than still_step_m, its direction is the last moving
    segment's before it, or the agent's current heading when none has moved yet (a mode that
    stands still keeps the pose the agent has, instead of atan2(0, 0) = 0, the scene's x axis).
    (kraken.train.displacement_headings is the per-step heading the model's covariance uses.)

    Args:
      traj: float (..., K, P, 2) modes.
      agent_heading: float (...,) each agent's current heading in traj's frame; None: 0.
      still_step_m: the segment length below which a mode counts as not moving.

    Returns:
      float64 (..., K, P).
    """
    traj = np.asarray(traj, np.float64)
    if agent_heading is None:
        return trajectory_headings(traj)
    d = np.diff(traj, axis=-2)
    moving = np.hypot(d[..., 0], d[..., 1]) >= still_step_m
    direction = np.arctan2(d[..., 1], d[..., 0])
    # Forward-fill over still segments: index of the last moving segment so far (-1: none).
    index = np.broadcast_to(np.arange(d.shape[-2]), moving.shape)
    last = np.maximum.accumulate(np.where(moving, index, -1), axis=-1)
    start = np.broadcast_to(np.asarray(agent_heading, np.float64)[..., None, None], moving.shape)
    direction = np.where(last >= 0, np.take_along_axis(direction, np.maximum(last, 0), axis=-1), start)
    heading = np.empty(traj.shape[:-1], np.float64)
    heading[..., 0] = direction[..., 0]
    heading[..., -1] = direction[..., -1]
    if traj.shape[-2] > 2:
        heading[..., 1:-1] = average_angle(direction[..., 1:], direction[..., :-1])
    return heading


def coincidence_matrix(
    traj, speed, type_config: GmpTypeConfig, metrics: MotionMetricsConfig = CHALLENGE_CONFIG, agent_heading=None
):
    """Whether mode j lies inside mode i's scaled hit window, at every compared point.

    The window at a measurement step is the Waymo one (lateral and longitudinal thresholds
    times the speed scale of the agent's current speed, times `threshold`), oriented along mode
    i's own heading there (`mode_headings`), since the ground-truth heading is unknown at
    inference.

    Args:
      traj: float (..., K, P, 2) modes in the op's point layout.
      speed: float (...,) current speed of each agent, m/s.
      agent_heading: float (...,) current heading of each agent in traj's frame, for modes
        that do not move; None: 0 (the frame's x axis).

    Returns:
      bool (..., K, K), [i, j] true when j coincides with i (the diagonal is true).
    """
    traj = np.asarray(traj, np.float64)
    scale = metrics.speed_scale(np.asarray(speed, np.float64))[..., None, None] * type_config.threshold
    steps = metrics.step_configurations
    if type_config.criterion is Criterion.FINAL:
        steps = steps[-1:]
    heading = mode_headings(traj, agent_heading)
    out = np.ones(traj.shape[:-2] + (traj.shape[-3],), bool)
    for step in steps:
        s = step.measurement_step
        # mode j in mode i's frame: [..., i, j, 2]
        local = to_frame(traj[..., None, :, s, :], traj[..., :, None, s, :], heading[..., :, None, s])
        lon, lat = local[..., 0], local[..., 1]
        out &= (np.abs(lat) <= step.lateral_miss_threshold * scale) & (
            np.abs(lon) <= step.longitudinal_miss_threshold * scale
        )
    return out


def greedy_mode_processing(traj, prob, speed, object_type, config: GmpConfig = GmpConfig(), heading=None):
    """Greedy Mode Processing of marginal predictions.

    From the most probable unassigned mode, its bunch is every unassigned mode that coincides
    with it; the bunch becomes one survivor (per the type's elimination option) with the
    bunch's summed probability, in the slot of its most probable member. Repeat until every
    mode is assigned.

    Args:
      traj: float (B, K, P, 2) modes per agent, P = 16 (the op's points) or 80 (every track
        step, as in prediction files; the coincidence uses the op's points).
      prob: float (B, K) mode probabilities.
      speed: float (B,) current speed, m/s (scales the hit window).
      object_type: int (B,) Track.ObjectType; types without settings pass through unchanged.
      config: settings per type.
      heading: float (B,) current heading of each agent in traj's frame (orients the windows
        of modes that do not move); None: 0, the frame's x axis.

    Returns:
      (traj, prob, valid): float64 (B, K, P, 2), float64 (B, K) and bool (B, K). Eliminated
      slots have valid False and probability 0 (their trajectory is left as given); the
      probabilities of each agent keep their sum.
    """
    traj = np.array(traj, np.float64)
    prob = np.array(prob, np.float64)
    speed = np.asarray(speed, np.float64)
    object_type = np.asarray(object_type)
    if traj.ndim != 4 or traj.shape[-1] != 2 or prob.shape != traj.shape[:2]:
        raise ValueError(f"traj should be (B, K, P, 2) and prob (B, K), got {traj.shape} and {prob.shape}")
    points = op_points(traj, config.metrics)
    B, K = prob.shape
    out_traj, out_prob, valid = traj.copy(), prob.copy(), np.ones((B, K), bool)
    for t in (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST):
        type_config = config.for_type(t)
        rows = np.flatnonzero(object_type == t)
        if type_config is None or len(rows) == 0 or type_config.threshold == 0:
            continue
        coincide = coincidence_matrix(
            points[rows],
            speed[rows],
            type_config,
            config.metrics,
            None if heading is None else np.asarray(heading, np.float64)[rows],
        )
        out_traj[rows], out_prob[rows], valid[rows] = greedy_merge(
            traj[rows], prob[rows], coincide, type_config.elimination
        )
    return out_traj, out_prob, valid


def op_points(traj: np.ndarray, metrics: MotionMetricsConfig = CHALLENGE_CONFIG) -> np.ndarray:
    """The op's P prediction points of trajectories given either at them (P = 16) or at every
    track step after the current one (track_future_samples = 80, as in prediction files)."""
    P, F = metrics.num_prediction_steps, metrics.track_future_samples
    if traj.shape[-2] == P:
        return traj
    if traj.shape[-2] == F:
        return traj[..., metrics.ratio - 1 :: metrics.ratio, :]
    raise ValueError(f"trajectories should have {P} (op layout) or {F} (every track step) points, got {traj.shape[-2]}")


def greedy_merge(x: np.ndarray, p: np.ndarray, coincide: np.ndarray, elimination: Elimination):
    """The greedy pass on precomputed coincidence matrices.

    Args:
      x: float64 (R, K, T, C) modes (any point layout; C coordinates, e.g. 2, or a composite).
      p: float64 (R, K) probabilities.
      coincide: bool (R, K, K), [i, j] true when j falls in i's window.
      elimination: how a bunch is reduced.

    Returns:
      (x, p, alive) as in greedy_mode_processing.
    """
    R, K = p.shape
    elimination = Elimination(elimination)
    order = np.argsort(-p, axis=1, kind="stable")
    assigned = np.zeros((R, K), bool)
    new_x, new_p, alive = x.copy(), np.zeros_like(p), np.zeros((R, K), bool)
    r = np.arange(R)
    for rank in range(K):
        lead = order[:, rank]
        active = ~assigned[r, lead]
        bunch = active[:, None] & ~assigned & coincide[r, lead]  # [R, K], includes the leader
        assigned |= bunch
        weight = bunch * (p if elimination is Elimination.WEIGHTED_AVERAGE else 1.0)
        total = weight.sum(1)
        if elimination is not Elimination.KEEP_MOST_PROBABLE:
            mean = np.einsum("rk,rk...->r...", weight, x) / np.where(total > 0, total, 1.0).reshape(
                (R,) + (1,) * (x.ndim - 2)
            )
            new_x[r[active], lead[active]] = mean[active]
        new_p[r[active], lead[active]] = (bunch * p).sum(1)[active]
        alive[r[active], lead[active]] = True
    return new_x, new_p, alive
