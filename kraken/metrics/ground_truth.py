"""Ground truth for scoring: one scenario's tracks in the metrics op's layout, and its factories.

`ground_truth_from_scene` is exact (every state, velocities included: raw WOMD records or
kraken.synth scenes). `ground_truth_from_sample` comes from a shard's sample (kraken.format):
the agents valid at the current step, the current state and the future positions and
headings; the future velocities, which only the trajectory classification of mAP reads, are
finite differences of the positions, and the boxes keep their current size. Both give a
`GroundTruth` in the global frame; scoring moves it to each scenario's scene frame (the
prediction file's origin, `op_ground_truth`) so that float32 keeps millimetres.

No file I/O here: kraken.cli.scoring_files finds and decodes the files.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kraken.scene.timeline import CURRENT_INDEX, NUM_STEPS, STEPS_PER_SECOND

__all__ = [
    "NUM_TRACK_STEPS",
    "CURRENT_STEP",
    "GroundTruth",
    "ground_truth_from_scene",
    "ground_truth_from_sample",
    "current_speed",
    "op_ground_truth",
]

NUM_TRACK_STEPS = NUM_STEPS  # the op's track steps at 10 Hz: 10 past, the current one (CURRENT_STEP), 80 future
CURRENT_STEP = CURRENT_INDEX


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """One scenario's tracks in the op's layout, global frame.

    Attributes:
      scenario_id: the scenario.
      object_id: int64 (A,) track ids; object_type: int64 (A,).
      trajectory: float64 (A, 91, 7) [x, y, length, width, heading, vx, vy]; -1 where invalid.
      valid: bool (A, 91).
      tracks_to_predict: int64 track ids to predict (motion challenge).
      objects_of_interest: int64 track ids of the interacting pair (interaction challenge).
      exact: False when derived from a shard (approximate future velocities and sizes).
    """

    scenario_id: str
    object_id: np.ndarray
    object_type: np.ndarray
    trajectory: np.ndarray
    valid: np.ndarray
    tracks_to_predict: np.ndarray
    objects_of_interest: np.ndarray
    exact: bool = True

    def validate(self) -> None:
        """Checks shapes, dtypes and that the ids to score are tracks of the scenario.

        Raises:
          ValueError: naming the scenario, the field, the expected and the received shape or dtype.
        """
        A = len(self.object_id)
        want = {
            "object_id": ((A,), np.int64),
            "object_type": ((A,), np.int64),
            "trajectory": ((A, NUM_TRACK_STEPS, 7), np.float64),
            "valid": ((A, NUM_TRACK_STEPS), np.bool_),
        }
        for name, (shape, dtype) in want.items():
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.shape != shape or arr.dtype != dtype:
                got = (getattr(arr, "shape", None), getattr(arr, "dtype", type(arr).__name__))
                raise ValueError(
                    f"ground truth of scenario {self.scenario_id}: {name} should be {np.dtype(dtype)} "
                    f"{shape}, got {got[1]} {got[0]}"
                )
        for name in ("tracks_to_predict", "objects_of_interest"):
            ids = getattr(self, name)
            if not isinstance(ids, np.ndarray) or ids.ndim != 1 or ids.dtype != np.int64:
                raise ValueError(
                    f"ground truth of scenario {self.scenario_id}: {name} should be int64 (n,), got "
                    f"{getattr(ids, 'dtype', type(ids).__name__)} {getattr(ids, 'shape', None)}"
                )
            unknown = sorted(set(ids.tolist()) - set(self.object_id.tolist()))
            if unknown:
                raise ValueError(
                    f"ground truth of scenario {self.scenario_id}: {name} should be track ids of the "
                    f"scenario, got unknown ids {unknown}"
                )

    def rows(self, ids) -> np.ndarray:
        """Rows of the track ids (-1 where absent)."""
        lookup = {int(v): i for i, v in enumerate(self.object_id)}
        return np.array([lookup.get(int(v), -1) for v in np.asarray(ids).reshape(-1)], np.int64).reshape(np.shape(ids))


def ground_truth_from_scene(scene) -> GroundTruth:
    """From a kraken.scene.Scene (raw records or kraken.synth); a testing scene's 11 steps are padded invalid."""
    t = scene.tracks
    n = min(t.x.shape[1], NUM_TRACK_STEPS)
    traj = np.full((len(t.id), NUM_TRACK_STEPS, 7), -1.0)
    valid = np.zeros((len(t.id), NUM_TRACK_STEPS), bool)
    fields = [t.x, t.y, t.length, t.width, t.heading, t.vx, t.vy]
    traj[:, :n] = np.stack([np.asarray(f, np.float64)[:, :n] for f in fields], axis=-1)
    valid[:, :n] = t.valid[:, :n]
    traj[~valid] = -1.0
    gt = GroundTruth(
        scenario_id=scene.scenario_id,
        object_id=t.id.astype(np.int64),
        object_type=t.object_type.astype(np.int64),
        trajectory=traj,
        valid=valid,
        tracks_to_predict=t.id[np.asarray(scene.tracks_to_predict, np.int64)].astype(np.int64),
        objects_of_interest=np.asarray(scene.objects_of_interest, np.int64),
    )
    gt.validate()
    return gt


def ground_truth_from_sample(sample) -> GroundTruth:
    """From a kraken.format.sample.Sample (a shard): current step and future only (history invalid)."""
    origin = np.asarray(sample.meta["origin"], np.float64)
    cur = np.asarray(sample.current, np.float64)  # x, y, heading, vx, vy, length, width, height (scene frame)
    A = len(sample.id)
    traj = np.full((A, NUM_TRACK_STEPS, 7), -1.0)
    valid = np.zeros((A, NUM_TRACK_STEPS), bool)
    traj[:, CURRENT_STEP] = np.stack(
        [cur[:, 0] + origin[0], cur[:, 1] + origin[1], cur[:, 5], cur[:, 6], cur[:, 2], cur[:, 3], cur[:, 4]], axis=-1
    )
    valid[:, CURRENT_STEP] = True
    if sample.future is not None:
        fut = np.asarray(sample.future, np.float64)
        fv = np.asarray(sample.future_valid, bool)
        F = min(fut.shape[1], NUM_TRACK_STEPS - CURRENT_STEP - 1)
        xy = np.concatenate([cur[:, None, :2], fut[:, :F, :2]], axis=1)  # [A, F+1, 2]
        ok = np.concatenate([np.ones((A, 1), bool), fv[:, :F]], axis=1)
        # Velocities by differences with the previous step where both are observed, else the next.
        back = np.diff(xy, axis=1) * STEPS_PER_SECOND  # step k+1 minus step k
        vel = np.zeros((A, F, 2))
        has_back = ok[:, :-1] & ok[:, 1:]
        vel[has_back] = back[has_back]
        nxt = np.zeros_like(has_back)
        nxt[:, :-1] = ok[:, 1:-1] & ok[:, 2:] & ~has_back[:, :-1]
        vel[:, :-1][nxt[:, :-1]] = back[:, 1:][nxt[:, :-1]]
        block = np.concatenate(
            [xy[:, 1:] + origin, np.repeat(cur[:, None, 5:7], F, axis=1), fut[:, :F, 2:3], vel], axis=-1
        )
        traj[:, CURRENT_STEP + 1 : CURRENT_STEP + 1 + F] = block
        valid[:, CURRENT_STEP + 1 : CURRENT_STEP + 1 + F] = fv[:, :F]
        traj[~valid] = -1.0
    ids = np.asarray(sample.id, np.int64)
    gt = GroundTruth(
        scenario_id=sample.scenario_id,
        object_id=ids,
        object_type=np.asarray(sample.type, np.int64),
        trajectory=traj,
        valid=valid,
        tracks_to_predict=ids[np.asarray(sample.is_predict, bool)],
        objects_of_interest=ids[np.asarray(sample.is_interest, bool)],
        exact=False,
    )
    gt.validate()
    return gt


def current_speed(gt: GroundTruth, object_ids) -> np.ndarray:
    """Current speed (m/s) of the given track ids (0 where unknown); GMP's speed scale reads it."""
    rows = gt.rows(object_ids)
    v = gt.trajectory[np.maximum(rows, 0), CURRENT_STEP, 5:7]
    return np.where((rows >= 0) & gt.valid[np.maximum(rows, 0), CURRENT_STEP], np.hypot(v[..., 0], v[..., 1]), 0.0)


def op_ground_truth(gt: GroundTruth, origin) -> tuple[np.ndarray, np.ndarray]:
    """The op's ground_truth_trajectory float32 (A, 91, 7) in the scene frame at `origin` (-1 where
    invalid) and ground_truth_is_valid bool (A, 91)."""
    traj = gt.trajectory.copy()
    traj[..., :2] -= origin
    traj[~gt.valid] = -1.0
    return traj.astype(np.float32), gt.valid
