"""Fixed-point storage of trajectories: what is stored, and its error bounds.

Stored instead of the float arrays of a Sample (docs/FORMAT.md, "Quantisation"):
- history_q: int16 (A, H, 5): x, y in units of POSITION_UNIT (1 cm), heading in ANGLE_UNIT
  (1e-4 rad), vx, vy in SPEED_UNIT (1 cm/s), agent frame. Error <= half a unit; the range is
  +-327.67 m / +-327.67 m/s, which no history of 1.1 s reaches (values beyond are clipped).
- future_dxy: int16 or int32 (A, F, 2): the future position on the 1 cm grid of the scene
  frame, as per-step increments from the agent's current position rounded to that grid; steps
  not valid repeat the previous position, so their increment is 0. int32 only when some
  increment does not fit int16 (a 327 m jump).
- future_heading: int16 (A, F): the heading wrapped to [-pi, pi), in ANGLE_UNIT (so -31416 to
  31416: the grid's nearest points to +-pi lie a little beyond it).
Decoding divides the integers by the units per metre (radian, m/s) in float64 and rounds to
float32: the arithmetic of numcodecs' FixedScaleOffset, so that a Zarr store holding these
values as floats through that filter gives any zarr reader the same bits (kraken.format
.zarr_store). A featurizer stores `dequantized(quantized(x))`, so encoding a Sample and
decoding it gives back the same bits.
"""

from __future__ import annotations

import numpy as np

from kraken.geometry import wrap_angle

__all__ = [
    "POSITION_UNIT",
    "ANGLE_UNIT",
    "SPEED_UNIT",
    "POSITION_SCALE",
    "ANGLE_SCALE",
    "SPEED_SCALE",
    "HISTORY_SCALES",
    "quantize_history",
    "dequantize_history",
    "quantize_future",
    "dequantize_future",
]

POSITION_UNIT = 0.01
ANGLE_UNIT = 1e-4
SPEED_UNIT = 0.01
_HISTORY_UNITS = np.array([POSITION_UNIT, POSITION_UNIT, ANGLE_UNIT, SPEED_UNIT, SPEED_UNIT])
# Units per metre / radian / (m/s): what the integers are divided by (exact in float64).
POSITION_SCALE, ANGLE_SCALE, SPEED_SCALE = 100, 10000, 100
HISTORY_SCALES = np.array([POSITION_SCALE, POSITION_SCALE, ANGLE_SCALE, SPEED_SCALE, SPEED_SCALE], np.float64)
_I16 = np.iinfo(np.int16)


def quantize_history(history: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """float (A, H, 5) agent-frame history -> int16 history_q (0 where invalid)."""
    q = np.round(history.astype(np.float64) / _HISTORY_UNITS)
    q = np.clip(q, _I16.min, _I16.max)
    return np.where(valid[..., None], q, 0).astype(np.int16)


def dequantize_history(history_q: np.ndarray) -> np.ndarray:
    return (history_q / HISTORY_SCALES).astype(np.float32)


def _grid_cm(xy: np.ndarray) -> np.ndarray:
    """float metres -> int64 centimetres, the nearest."""
    return np.round(np.asarray(xy, np.float64) * POSITION_SCALE).astype(np.int64)


def quantize_future(future: np.ndarray, valid: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float (A, F, 3) scene-frame future -> (future_dxy int16|int32 (A, F, 2), future_heading int16 (A, F))."""
    q = _grid_cm(future[..., :2])
    # Invalid steps repeat the last valid position (or the current one) so increments stay small.
    steps = np.arange(valid.shape[1])
    last = np.maximum.accumulate(np.where(valid, steps, -1), axis=1)
    held = np.take_along_axis(q, np.maximum(last, 0)[..., None], axis=1)
    base = _grid_cm(current[:, :2])[:, None, :]
    q = np.where((last >= 0)[..., None], held, base)
    dxy = np.diff(q, axis=1, prepend=base)
    fits = dxy.size == 0 or (dxy.min() >= _I16.min and dxy.max() <= _I16.max)
    dxy = dxy.astype(np.int16 if fits else np.int32)
    heading = future[..., 2].astype(np.float64)
    # Wrapped to [-pi, pi), but a heading within a unit of that range stays: pi rounds to the
    # grid's 31416 units, a little beyond pi, and quantizing again must give it back.
    heading = np.where(np.abs(heading) <= np.pi + ANGLE_UNIT, heading, wrap_angle(heading))
    qh = np.clip(np.round(heading * ANGLE_SCALE), _I16.min, _I16.max)
    return dxy, np.where(valid, qh, 0).astype(np.int16)


def dequantize_future(dxy: np.ndarray, heading_q: np.ndarray, valid: np.ndarray, current: np.ndarray) -> np.ndarray:
    """The inverse of quantize_future: float32 (A, F, 3), 0 where invalid."""
    cm = np.cumsum(dxy, axis=1, dtype=np.int64)
    cm += _grid_cm(current[:, :2])[:, None, :]
    out = np.zeros((*valid.shape, 3), np.float32)
    # Channel by channel on contiguous arrays: numpy loops over a last axis of 3 element by element.
    for coord in (0, 1):  # x, y
        np.copyto(out[..., coord], (cm[..., coord] / POSITION_SCALE).astype(np.float32), where=valid)
    np.copyto(out[..., 2], (heading_q / ANGLE_SCALE).astype(np.float32), where=valid)
    return out
