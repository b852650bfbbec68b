"""Per-agent features of a scene: current pose, local-frame history, future, interest masks.

Frames:
- scene frame: the global axes translated to the origin (the SDC's position at the current
  step, the raster centre). Positions in metres, headings in radians counter-clockwise from +x,
  velocities in m/s.
- agent frame: origin at the agent's position at the current step, +x along its heading then.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from kraken.format.sample import AgentArrays
from kraken.geometry import to_frame, wrap_angle
from kraken.scene import Scene
from kraken.scene.timeline import FUTURE_STEPS, HISTORY_STEPS

__all__ = [
    "AgentConfig",
    "AgentFeatures",
    "agent_features_from_scene",
    "interpolate_gaps",
    "to_agent_frame",
]


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Attributes:
    history_steps: past steps kept, the current one included (11 = 1.1 s at 10 Hz).
    future_steps: steps after the current one kept as targets (80 = 8 s).
    max_gap: interior gaps of up to this many missing steps in the history are filled by
      linear interpolation; longer gaps stay invalid.
    """

    history_steps: int = HISTORY_STEPS
    future_steps: int = FUTURE_STEPS
    max_gap: int = 5

    def __post_init__(self):
        for name in ("history_steps", "future_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} should be >= 1, got {getattr(self, name)}")
        if self.max_gap < 0:
            raise ValueError(f"max_gap should be >= 0, got {self.max_gap}")


@dataclasses.dataclass(frozen=True)
class AgentFeatures(AgentArrays):
    """Features of the A agents valid at the current step, in track order: the contract's agent
    arrays (kraken.format.sample.AgentArrays declares the fields), before quantization.

    Attributes:
      track_index: int32 (A,) row in the scenario's tracks.
      id: int32 (A,) track id.
      type: int8 (A,) ObjectType.
      is_sdc, is_predict, is_interest: bool (A,) the SDC; in tracks_to_predict; in
        objects_of_interest.
      difficulty: int8 (A,) tracks_to_predict difficulty (0 when not to predict).
      current: float32 (A, 8) x, y, heading, vx, vy, length, width, height at the current step,
        scene frame.
      history: float32 (A, H, 5) x, y, heading, vx, vy in the agent frame, oldest step first,
        the current step last; 0 where invalid.
      history_valid: bool (A, H) observed or interpolated.
      future: float32 (A, F, 3) x, y, heading in the scene frame after the current step; 0
        where invalid. None for the testing split.
      future_valid: bool (A, F) observed (never interpolated). None for the testing split.
    """


def interpolate_gaps(
    values: np.ndarray, valid: np.ndarray, max_gap: int, angle_columns: tuple[int, ...] = ()
) -> tuple[np.ndarray, np.ndarray]:
    """Fills interior gaps of at most `max_gap` steps by linear interpolation along time.

    Args:
      values: (..., T, C) float.
      valid: (..., T) bool.
      max_gap: longest gap filled; gaps before the first or after the last valid step are
        never filled (there is nothing to interpolate from).
      angle_columns: columns holding angles, interpolated along the shorter way round.

    Returns:
      (values, valid) with the filled steps set.
    """
    values = values.copy()
    valid = valid.copy()
    t = np.arange(valid.shape[-1])
    # Index of the previous and next valid step for every step (-1 / T when none).
    prev_idx = np.maximum.accumulate(np.where(valid, t, -1), axis=-1)
    next_idx = np.flip(np.minimum.accumulate(np.flip(np.where(valid, t, valid.shape[-1]), -1), axis=-1), -1)
    gap = next_idx - prev_idx - 1
    fill = ~valid & (prev_idx >= 0) & (next_idx < valid.shape[-1]) & (gap <= max_gap)
    if fill.any():
        rows = np.nonzero(fill)
        p, n = prev_idx[fill], next_idx[fill]
        w = ((t[rows[-1]] - p) / (n - p))[:, None]
        lead = rows[:-1]
        before = values[(*lead, p)]
        delta = values[(*lead, n)] - before
        for col in angle_columns:
            delta[:, col] = wrap_angle(delta[:, col])
        filled = before + delta * w
        for col in angle_columns:
            filled[:, col] = wrap_angle(filled[:, col])
        values[fill] = filled
        valid[fill] = True
    return values, valid


def to_agent_frame(xy: np.ndarray, origin: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Rotates and translates points into each agent's frame.

    Args:
      xy: (A, T, 2) points.
      origin: (A, 2) agent positions.
      heading: (A,) agent headings.
    """
    return to_frame(xy, origin[:, None, :], heading[:, None])


def agent_features_from_scene(scene: Scene, origin: np.ndarray, config: AgentConfig = AgentConfig()) -> AgentFeatures:
    """Agent features of one scene (see AgentFeatures for shapes and frames).

    Args:
      scene: the decoded scenario.
      origin: float64 (2,) the scene-frame origin (the raster centre).
      config: history/future lengths and interpolation.
    """
    tr = scene.tracks
    c = scene.current_time_index
    rows = np.flatnonzero(tr.valid[:, c]).astype(np.int32)
    h = config.history_steps
    first = c - h + 1
    # Steps before the recording started are simply invalid.
    hist_steps = np.arange(first, c + 1)
    inside = hist_steps >= 0
    steps = np.clip(hist_steps, 0, None)

    x = tr.x[rows] - origin[0]
    y = tr.y[rows] - origin[1]
    heading = tr.heading[rows].astype(np.float64)
    pose = np.stack([x, y, heading, tr.vx[rows], tr.vy[rows]], axis=-1)
    past_valid = tr.valid[rows][:, : c + 1]
    # Interpolate over the past only (never with the future: it is the target).
    past, past_valid = interpolate_gaps(pose[:, : c + 1], past_valid, config.max_gap, angle_columns=(2,))
    hist = past[:, steps] * inside[None, :, None]
    hist_valid = past_valid[:, steps] & inside[None, :]

    cur = pose[:, c]
    cur_heading = heading[:, c]
    local_xy = to_agent_frame(hist[..., :2], cur[:, :2], cur_heading)
    local_v = to_frame(hist[..., 3:5], None, cur_heading[:, None])
    local_heading = wrap_angle(hist[..., 2] - cur_heading[:, None])
    history = np.concatenate([local_xy, local_heading[..., None], local_v], axis=-1)
    history = np.where(hist_valid[..., None], history, 0.0).astype(np.float32)

    current = np.stack(
        [
            x[:, c],
            y[:, c],
            wrap_angle(cur_heading),
            tr.vx[rows, c],
            tr.vy[rows, c],
            tr.length[rows, c],
            tr.width[rows, c],
            tr.height[rows, c],
        ],
        axis=-1,
    ).astype(np.float32)

    future = future_valid = None
    if scene.num_steps > c + 1:
        f = config.future_steps
        fut_steps = np.arange(c + 1, c + 1 + f)
        present = fut_steps < scene.num_steps
        fs = np.clip(fut_steps, 0, scene.num_steps - 1)
        future_valid = tr.valid[rows][:, fs] & present[None, :]
        future = np.stack([x[:, fs], y[:, fs], wrap_angle(heading[:, fs])], axis=-1)
        future = np.where(future_valid[..., None], future, 0.0).astype(np.float32)

    predict = np.zeros(len(rows), bool)
    difficulty = np.zeros(len(rows), np.int8)
    position = {int(r): i for i, r in enumerate(rows)}
    for index, level in zip(scene.tracks_to_predict.tolist(), scene.difficulty.tolist()):
        if index in position:
            predict[position[index]] = True
            difficulty[position[index]] = level
    return AgentFeatures(
        track_index=rows,
        id=tr.id[rows],
        type=tr.object_type[rows],
        is_sdc=rows == scene.sdc_track_index,
        is_predict=predict,
        is_interest=np.isin(tr.id[rows], scene.objects_of_interest),
        difficulty=difficulty,
        current=current,
        history=history,
        history_valid=hist_valid,
        future=future,
        future_valid=future_valid,
    )
