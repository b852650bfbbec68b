"""Raster configuration and geometry: which metre of the world each pixel shows.

Geometry (tested in tests/kraken/raster/test_geometry.py):
- The raster is `size` x `size` pixels (H = W = size, default 400) of `resolution` metres
  (default 0.75 m, so +-150 m), centred on the SDC's position (cx, cy) at the current step.
- Raster frame: the global frame translated to (cx, cy); with `rotate_to_sdc=True` also rotated
  by the SDC's heading h at the current step, so the SDC points along the raster's +x. Every
  angle (lane direction) and vector (velocity) in the raster is in this frame. `Raster.angle`
  records the rotation (h, or 0 when not rotated).
- Axes: +x is to the right (increasing column), +y is up (row 0 is the top row), as on a map.
- Pixel (row, col) has its centre at raster-frame coordinates
      x = (col + 0.5 - W/2) * resolution,   y = (H/2 - row - 0.5) * resolution,
  i.e. at x = cx + (col + 0.5 - W/2) * res, y = cy + (H/2 - row - 0.5) * res when unrotated.
  With an even size the SDC sits on the corner shared by the four middle pixels.
- Continuous pixel coordinates: u = x / res + W/2 (columns), v = H/2 - y / res (rows). A point
  belongs to pixel (floor(v), floor(u)); it is inside the raster when 0 <= u < W and
  0 <= v < H. Points outside are dropped.
- Polylines (lanes): consecutive points farther apart than one pixel (Euclidean, in pixels) get
  evenly spaced points added along the segment, so no step between neighbouring points
  exceeds one pixel in x or y and the drawn pixels are 8-connected (no gaps). WOMD lanes are
  0.5 m apart, under a 0.75 m pixel, so real lanes are drawn point for point. Segments are
  clipped to the raster first, so far-away features cost nothing.
- Polygon outlines (crosswalks, speed bumps) are their closed rings drawn as polylines, as
  lanes are. Filled polygons (crosswalks, speed bumps and driveways in the road area) are
  filled by OpenCV with 4 fractional bits (1/16 px): OpenCV's integer coordinate c is the
  centre of pixel c, so a vertex goes to (u - 0.5, v - 0.5), and roughly the pixels whose
  centre is inside are set. OpenCV clips them; polygons wholly outside are skipped.
- Boxes (agents) and disks (stop signs): a pixel is set when its centre lies inside the shape
  (edges included). The pixel that holds the shape's centre is always set too, so an agent or
  sign smaller than a pixel still shows. Shapes partly outside are clipped; wholly outside ones
  draw nothing.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from kraken.format.sample import RasterGeometry
from kraken.geometry import to_frame
from kraken.scene import SignalState

__all__ = ["RasterConfig", "DEFAULT_CONFIG", "xy_to_uv", "pixel_centers_xy", "frame_of"]


@dataclasses.dataclass(frozen=True)
class RasterConfig:
    """How a scene becomes a raster (see the module docstring for the geometry).

    Attributes:
      size: raster height and width in pixels.
      resolution: metres per pixel.
      rotate_to_sdc: rotate the raster so the SDC's heading points along +x.
      lane_width_m: width at which lane centres are drawn into the road-area mask.
      stop_sign_radius_m: radius of each stop sign's disk.
      unavailable_states: SignalState codes that make a lane unavailable at the current step.
    """

    size: int = 400
    resolution: float = 0.75
    rotate_to_sdc: bool = False
    lane_width_m: float = 3.6
    stop_sign_radius_m: float = 1.5
    unavailable_states: tuple[int, ...] = (SignalState.STOP, SignalState.ARROW_STOP)

    def __post_init__(self):
        if not isinstance(self.rotate_to_sdc, bool):
            raise ValueError(f"rotate_to_sdc should be true or false, got {self.rotate_to_sdc!r}")
        if not isinstance(self.size, int) or isinstance(self.size, bool) or not 1 <= self.size <= 8192:
            raise ValueError(f"size should be an int in 1..8192, got {self.size!r}")
        if not (isinstance(self.resolution, (int, float)) and math.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"resolution should be a finite number > 0 (metres per pixel), got {self.resolution!r}")
        for name in ("lane_width_m", "stop_sign_radius_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} should be a finite number >= 0, got {value!r}")
        states = tuple(self.unavailable_states)
        if any(int(s) not in SignalState._value2member_map_ for s in states):
            raise ValueError(f"unavailable_states should hold SignalState codes, got {self.unavailable_states!r}")
        object.__setattr__(self, "unavailable_states", tuple(SignalState(int(s)) for s in states))

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.size, self.size)

    @property
    def extent_m(self) -> float:
        """Side of the raster in metres."""
        return self.size * self.resolution

    @property
    def geometry(self) -> RasterGeometry:
        """Size, resolution and rotation: what every sample's meta records of this config."""
        return RasterGeometry(self.size, float(self.resolution), self.rotate_to_sdc)


DEFAULT_CONFIG = RasterConfig()


def frame_of(scene, config: RasterConfig) -> tuple[np.ndarray, float]:
    """The raster frame of a scene: the SDC's position and the frame's rotation.

    Args:
      scene: a `kraken.scene.Scene`.
      config: the raster configuration.

    Returns:
      (center float64 (2,) global x, y in metres; angle in radians: the SDC heading when
      `config.rotate_to_sdc`, else 0.0).

    Raises:
      ValueError: the SDC index is out of range or the SDC is not valid at the current step.
    """
    t, i, now = scene.tracks, scene.sdc_track_index, scene.current_time_index
    if not 0 <= i < t.num_tracks or not 0 <= now < t.num_steps:
        raise ValueError(
            f"scene {scene.scenario_id}: sdc_track_index {i} and current_time_index {now} should "
            f"index tracks of shape ({t.num_tracks}, {t.num_steps})"
        )
    if not t.valid[i, now]:
        raise ValueError(
            f"scene {scene.scenario_id}: the SDC (track {i}) should be valid at the current step "
            f"{now} to centre the raster, got valid=False"
        )
    center = np.array([t.x[i, now], t.y[i, now]], np.float64)
    angle = float(t.heading[i, now]) if config.rotate_to_sdc else 0.0
    return center, angle


def xy_to_uv(xy: np.ndarray, center: np.ndarray, angle: float, config: RasterConfig | RasterGeometry) -> np.ndarray:
    """Continuous pixel coordinates of global points (or scene-frame points, with center (0, 0)).

    Args:
      xy: float (..., 2) global x, y in metres.
      center: float64 (2,) raster centre, global frame.
      angle: rotation of the raster frame (radians, counter-clockwise).
      config: the raster configuration, or a sample's geometry (only size and resolution are read).

    Returns:
      float64 (..., 2) (u, v): u along columns, v along rows; the point is in pixel
      (floor(v), floor(u)).
    """
    d = np.asarray(xy, np.float64) - center
    if angle:
        d = to_frame(d, None, angle)
    half = config.size / 2.0
    scale = 1.0 / config.resolution
    return np.stack([d[..., 0] * scale + half, half - d[..., 1] * scale], axis=-1)


def pixel_centers_xy(
    rows: np.ndarray, cols: np.ndarray, center: np.ndarray, angle: float, config: RasterConfig
) -> np.ndarray:
    """Global coordinates of pixel centres (the inverse of `xy_to_uv` at u = col + 0.5, v = row + 0.5).

    Args:
      rows, cols: int (...) pixel indices.
      center, angle: the raster frame (see `frame_of`).
      config: the raster configuration.

    Returns:
      float64 (..., 2) global x, y in metres.
    """
    half, res = config.size / 2.0, config.resolution
    x = (np.asarray(cols, np.float64) + 0.5 - half) * res
    y = (half - np.asarray(rows, np.float64) - 0.5) * res
    c, s = math.cos(angle), math.sin(angle)
    return np.stack([center[0] + c * x - s * y, center[1] + s * x + c * y], axis=-1)
