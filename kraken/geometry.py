"""Plane geometry on numpy arrays: angle wrapping and 2-D rigid frame changes.

A frame is an origin (x, y) and an angle (radians, counter-clockwise from +x): the scene frame
of a sample, an agent's frame at its current pose, the synthetic map's frame. `to_frame` and
`from_frame` are inverses:

    local = to_frame(xy, origin, angle)        # R(-angle) (xy - origin)
    xy    = from_frame(local, origin, angle)   # R(angle) local + origin

Arguments broadcast as numpy does: points (..., 2), origins (..., 2) and angles (...) of
broadcastable leading shapes, e.g. (A, T, 2) points, (A, 1, 2) origins, (A, 1) angles. The
arithmetic is written out (c * x + s * y, never a matrix product), so a result is the same to
the bit as the same formula written at a call site.

cos and sin come from `math` for a scalar angle and from numpy for an array: numpy's vectorised
kernels may differ from libm in the last bit (and between numpy versions), and the callers that
pass a scalar (the synthetic map, the raster frame) rely on math's results.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["wrap_angle", "cos_sin", "rotate", "to_frame", "from_frame"]

Angle = float | np.ndarray


def wrap_angle(angle: Angle) -> Angle:
    """Angles wrapped into [-pi, pi): (angle + pi) mod 2 pi - pi.

    Elementwise in the input's dtype (a float32 array stays float32, though numpy 1.23 makes a
    0-d one float64); a Python float gives a Python float. For float32 it gives the bits of the
    official metrics op's fmod-based wrap (kraken.metrics.motion); it does not give those of
    arctan2(sin, cos), and angles just below pi may wrap to -pi.
    """
    return (angle + np.pi) % (2 * np.pi) - np.pi


def cos_sin(angle: Angle) -> tuple[Angle, Angle]:
    """(cos, sin) of `angle`: math's for a scalar (Python or numpy), numpy's for an array."""
    if np.ndim(angle) == 0:
        angle = float(angle)
        return math.cos(angle), math.sin(angle)
    return np.cos(angle), np.sin(angle)


def rotate(xy: np.ndarray, angle: Angle) -> np.ndarray:
    """Points or vectors (..., 2) turned counter-clockwise by `angle`: R(angle) xy."""
    c, s = cos_sin(angle)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def to_frame(xy: np.ndarray, origin: np.ndarray | None, angle: Angle) -> np.ndarray:
    """Points (..., 2) into the frame at `origin` (..., 2) with +x along `angle`: R(-angle) (xy - origin).

    origin None: `xy` are vectors (velocities, displacements), turned only.
    """
    c, s = cos_sin(angle)
    d = xy if origin is None else xy - origin
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def from_frame(xy: np.ndarray, origin: np.ndarray, angle: Angle) -> np.ndarray:
    """Points (..., 2) in the frame at `origin` with +x along `angle` back out: R(angle) xy + origin."""
    c, s = cos_sin(angle)
    origin = np.asarray(origin)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y + origin[..., 0], s * x + c * y + origin[..., 1]], axis=-1)
