"""Fixed-point storage of trajectories (the sample contract since version 2): what is stored, and its error bounds.

Stored instead of the float arrays of a Sample (docs/FORMAT.md, "Quantisation"):
- history_q: int16 (A, H, 5): x, y in units of POSITION_UNIT (1 cm), heading in ANGLE_UNIT
  (1e-4 rad), vx, vy in SPEED_UNIT (1 cm/s), agent frame. Error <= half a unit; the range is
  +-327.67 m / +-327.67 m/s, which no history of 1.1 s reaches (values beyond are clipped).
- future_dxy: int16 or int32 (A, F, 2): per-step increments, in cm, of the position relative
  to the agent's current position (scene axes); steps not valid repeat the previous position,
  so their increment is 0. int32 only when some increment does not fit int16 (a 327 m jump).
- future_heading: int16 (A, F): heading relative to the current heading, wrapped to
  [-pi, pi), in ANGLE_UNIT.
Decoding rebuilds float32 arrays; a featurizer stores `dequantized(quantized(x))`, so encoding
a Sample and decoding it gives back the same bits.
"""

from __future__ import annotations

import numpy as np

from kraken.geometry import wrap_angle

__all__ = [
    "POSITION_UNIT",
    "ANGLE_UNIT",
    "SPEED_UNIT",
    "quantize_history",
    "dequantize_history",
    "quantize_future",
    "dequantize_future",
]

POSITION_UNIT = 0.01
ANGLE_UNIT = 1e-4
SPEED_UNIT = 0.01
_HISTORY_UNITS = np.array([POSITION_UNIT, POSITION_UNIT, ANGLE_UNIT, SPEED_UNIT, SPEED_UNIT])
_I16 = np.iinfo(np.int16)


def quantize_history(history: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """float (A, H, 5) agent-frame history -> int16 history_q (0 where invalid)."""
    q = np.round(history.astype(np.float64) / _HISTORY_UNITS)
    q = np.clip(q, _I16.min, _I16.max)
    return np.where(valid[..., None], q, 0).astype(np.int16)


def dequantize_history(history_q: np.ndarray) -> np.ndarray:
    return (history_q * _HISTORY_UNITS).astype(np.float32)


def quantize_future(future: np.ndarray, valid: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float (A, F, 3) scene-frame future -> (future_dxy int16|int32 (A, F, 2), future_heading int16 (A, F))."""
    rel = future[..., :2].astype(np.float64) - current[:, None, :2].astype(np.float64)
    q = np.round(rel / POSITION_UNIT).astype(np.int64)
    # Invalid steps repeat the last valid position (or the current one) so increments stay small.
    steps = np.arange(valid.shape[1])
    last = np.maximum.accumulate(np.where(valid, steps, -1), axis=1)
    held = np.take_along_axis(q, np.maximum(last, 0)[..., None], axis=1)
    q = np.where((last >= 0)[..., None], held, 0)
    dxy = np.diff(q, axis=1, prepend=0)
    fits = dxy.size == 0 or (dxy.min() >= _I16.min and dxy.max() <= _I16.max)
    dxy = dxy.astype(np.int16 if fits else np.int32)
    heading = wrap_angle(future[..., 2].astype(np.float64) - current[:, None, 2].astype(np.float64))
    qh = np.clip(np.round(heading / ANGLE_UNIT), _I16.min, _I16.max)
    return dxy, np.where(valid, qh, 0).astype(np.int16)


def dequantize_future(dxy: np.ndarray, heading_q: np.ndarray, valid: np.ndarray, current: np.ndarray) -> np.ndarray:
    """The inverse of quantize_future: float32 (A, F, 3), 0 where invalid.

    float32 throughout: positions within a few hundred metres keep ~1e-5 m, far below the
    0.5 cm quantisation, and the readers' hot path stays short.
    """
    rel = np.cumsum(dxy, axis=1, dtype=np.int64).astype(np.float32)
    rel *= np.float32(POSITION_UNIT)
    heading = heading_q.astype(np.float32)
    heading *= np.float32(ANGLE_UNIT)
    heading += current[:, None, 2]
    # Both terms lie in [-pi, pi), so one turn either way wraps the sum.
    np.subtract(heading, np.float32(2 * np.pi), out=heading, where=heading >= np.pi)
    np.add(heading, np.float32(2 * np.pi), out=heading, where=heading < -np.pi)
    # Work on contiguous arrays, then write each of the three interleaved channels once:
    # numpy loops over a last axis of 3 element by element.
    out = np.zeros((*valid.shape, 3), np.float32)
    for coord in (0, 1):  # x, y
        np.add(rel[..., coord], current[:, None, coord], out=out[..., coord], where=valid)
    np.copyto(out[..., 2], heading, where=valid)
    return out
