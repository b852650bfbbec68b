"""The metrics op's nine array arguments as one typed batch (`py_metrics_ops.motion_metrics` order)."""

from __future__ import annotations

import dataclasses

import numpy as np

from kraken.metrics.config import MotionMetricsConfig

__all__ = ["MotionMetricsBatch"]


def _array(value, name: str, dtype, ndim: int) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != ndim:
        raise ValueError(f"{name} should have {ndim} dimensions, got shape {arr.shape}")
    if dtype is np.int64 and arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} should have an integer dtype (int64), got {arr.dtype}")
    return arr.astype(dtype, copy=False)


def _expect_shape(arr: np.ndarray, name: str, shape: tuple) -> None:
    if arr.shape != shape:
        raise ValueError(f"{name} should have shape {shape}, got {arr.shape}")


@dataclasses.dataclass(frozen=True)
class MotionMetricsBatch:
    """One batch of the op's arguments: B scenarios, M prediction groups, K modes, N agents per
    group, A ground-truth agents, P prediction points, TG track steps.

    Marginal (motion) scoring is N = 1; joint (interaction) scoring is M = 1, N = 2.

    Attributes:
      prediction_trajectory: float32 (B, M, K, N, P, 2) x, y at the config's prediction steps.
      prediction_score: float32 (B, M, K) one confidence per mode (not normalised).
      ground_truth_trajectory: float32 (B, A, TG, 7) [x, y, length, width, heading, vx, vy].
      ground_truth_is_valid: bool (B, A, TG).
      prediction_ground_truth_indices: int64 (B, M, N) indices into A.
      prediction_ground_truth_indices_mask: bool (B, M, N) the used slots.
      object_type: int64 (B, A) Track.ObjectType codes.
      object_id: int64 (B, A).
      scenario_id: str (B,); entries sharing an id are one scenario.
    """

    prediction_trajectory: np.ndarray
    prediction_score: np.ndarray
    ground_truth_trajectory: np.ndarray
    ground_truth_is_valid: np.ndarray
    prediction_ground_truth_indices: np.ndarray
    prediction_ground_truth_indices_mask: np.ndarray
    object_type: np.ndarray
    object_id: np.ndarray
    scenario_id: np.ndarray

    @classmethod
    def from_arguments(
        cls,
        config: MotionMetricsConfig,
        prediction_trajectory,
        prediction_score,
        ground_truth_trajectory,
        ground_truth_is_valid,
        prediction_ground_truth_indices,
        prediction_ground_truth_indices_mask,
        object_type,
        object_id=None,
        scenario_id=None,
    ) -> MotionMetricsBatch:
        """The op's arguments (any array-likes) converted to the batch's dtypes, then validated.

        object_id defaults to tile(range(A)), scenario_id to one scenario per entry.
        """
        gt = np.asarray(ground_truth_trajectory)
        B, A = gt.shape[:2] if gt.ndim == 4 else (len(gt), 0)
        if object_id is None:
            object_id = np.tile(np.arange(A, dtype=np.int64), (B, 1))
        if scenario_id is None:
            scenario_id = np.arange(B).astype(str)
        sid = np.asarray(scenario_id)
        batch = cls(
            prediction_trajectory=_array(prediction_trajectory, "prediction_trajectory", np.float32, 6),
            prediction_score=_array(prediction_score, "prediction_score", np.float32, 3),
            ground_truth_trajectory=_array(gt, "ground_truth_trajectory", np.float32, 4),
            ground_truth_is_valid=_array(ground_truth_is_valid, "ground_truth_is_valid", bool, 3),
            prediction_ground_truth_indices=_array(
                prediction_ground_truth_indices, "prediction_ground_truth_indices", np.int64, 3
            ),
            prediction_ground_truth_indices_mask=_array(
                prediction_ground_truth_indices_mask, "prediction_ground_truth_indices_mask", bool, 3
            ),
            object_type=_array(object_type, "object_type", np.int64, 2),
            object_id=_array(object_id, "object_id", np.int64, 2),
            scenario_id=sid.astype(str) if sid.dtype.kind == "S" else sid,
        )
        batch.validate(config)
        return batch

    def validate(self, config: MotionMetricsConfig) -> None:
        """Checks every shape against the others and the config, and the indices' range.

        Raises:
          ValueError: naming the argument, the expected shape and the one received.
        """
        P, TG = config.num_prediction_steps, config.num_track_steps
        pt = self.prediction_trajectory
        if pt.ndim != 6:
            raise ValueError(f"prediction_trajectory should have 6 dimensions, got shape {pt.shape}")
        B, M, K, N, T, two = pt.shape
        if T != P or two != 2:
            raise ValueError(
                f"prediction_trajectory should have shape [B, M, K, N, {P}, 2] ({P} = track_future_samples * "
                f"prediction_steps_per_second / track_steps_per_second), got {pt.shape}"
            )
        gt = self.ground_truth_trajectory
        A = gt.shape[1] if gt.ndim == 4 else -1
        _expect_shape(self.prediction_score, "prediction_score", (B, M, K))
        _expect_shape(gt, "ground_truth_trajectory", (B, A, TG, 7))
        _expect_shape(self.ground_truth_is_valid, "ground_truth_is_valid", (B, A, TG))
        idx, mask = self.prediction_ground_truth_indices, self.prediction_ground_truth_indices_mask
        _expect_shape(idx, "prediction_ground_truth_indices", (B, M, N))
        _expect_shape(mask, "prediction_ground_truth_indices_mask", (B, M, N))
        _expect_shape(self.object_type, "object_type", (B, A))
        _expect_shape(self.object_id, "object_id", (B, A))
        _expect_shape(self.scenario_id, "scenario_id", (B,))
        bad = mask & ((idx < 0) | (idx >= A))
        if bad.any():
            where = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"prediction_ground_truth_indices should be in [0, {A}) where the mask is set, "
                f"got {int(idx[where])} at {list(where)}"
            )

    def arguments(self) -> dict:
        """The op's keyword arguments (no copies), e.g. `py_metrics_ops.motion_metrics(config=..., **b.arguments())`."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
