"""Raster -> RGB image for people to look at (not a model input).

Layers are painted in a fixed order, later ones on top:
  road_area         dark grey
  crosswalk         gold outline
  speed_bump        violet outline
  lane              light grey
  lane_speed_limit  lanes coloured by limit (turbo colour map over 0-70 mph), bike lanes cyan
  lane_direction    lanes coloured by direction hue (east red, north yellow-green, west cyan,
                    south violet)
  lane_available    unavailable lanes red (available ones light grey when `lane` is not drawn)
  stop_sign         magenta disk
  vehicle           blue
  pedestrian        orange
  cyclist           green
  *_vx, *_vy        that agent type's pixels by component: red positive, blue negative,
                    full colour at 20 m/s
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from kraken.raster.channels import CHANNEL_NAMES, VELOCITY_CHANNELS, decode_speed_limit, decode_velocity

__all__ = ["render", "DEFAULT_LAYERS", "LAYER_ORDER", "COLORS"]

COLORS = {
    "road_area": (60, 60, 60),
    "crosswalk": (255, 200, 0),
    "speed_bump": (180, 90, 255),
    "lane": (200, 200, 200),
    "bike_lane": (0, 230, 230),
    "unavailable": (235, 30, 30),
    "stop_sign": (255, 0, 255),
    "vehicle": (50, 110, 255),
    "pedestrian": (255, 150, 0),
    "cyclist": (0, 210, 70),
}
DEFAULT_LAYERS = (
    "road_area",
    "crosswalk",
    "speed_bump",
    "lane",
    "lane_available",
    "stop_sign",
    "vehicle",
    "pedestrian",
    "cyclist",
)
# Every layer, bottom to top: the order they are painted in.
LAYER_ORDER = (
    "road_area",
    "crosswalk",
    "speed_bump",
    "lane",
    "lane_speed_limit",
    "lane_direction",
    "lane_available",
    "stop_sign",
    "vehicle",
    "pedestrian",
    "cyclist",
    *VELOCITY_CHANNELS,
)


def _hue_rgb(hue_deg: np.ndarray) -> np.ndarray:
    """uint8 (n, 3) fully saturated RGB colours of hues in degrees."""
    hsv = np.stack(
        [
            np.asarray(hue_deg / 2, np.uint8) % 180,
            np.full(len(hue_deg), 255, np.uint8),
            np.full(len(hue_deg), 255, np.uint8),
        ],
        -1,
    )[None]
    return cv2.cvtColor(np.ascontiguousarray(hsv), cv2.COLOR_HSV2RGB)[0]


def render(raster, channels: Iterable[str] | None = None) -> np.ndarray:
    """Paints a raster's channels in distinct colours.

    Args:
      raster: a `kraken.raster.Raster`.
      channels: names of the channels to draw (see `CHANNEL_NAMES`); None draws
        `DEFAULT_LAYERS`.

    Returns:
      uint8 (H, W, 3) RGB image, row 0 at the top (north up unless the raster is rotated).

    Raises:
      ValueError: an unknown channel name.
    """
    wanted = set(DEFAULT_LAYERS if channels is None else channels)
    unknown = sorted(wanted - set(CHANNEL_NAMES))
    if unknown:
        raise ValueError(f"channels should be names from {', '.join(CHANNEL_NAMES)}; got {', '.join(unknown)}")
    image = np.zeros((*raster.map.shape[1:], 3), np.uint8)
    lane = raster.channel("lane") > 0
    for name in (n for n in LAYER_ORDER if n in wanted):
        plane = raster.channel(name)
        if name == "lane_speed_limit":
            mph, vehicle, bike = decode_speed_limit(plane)
            ramp = np.clip(mph[vehicle] / 70.0 * 255, 0, 255).astype(np.uint8)
            colors = cv2.applyColorMap(ramp.reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(-1, 3)
            image[vehicle] = colors[:, ::-1]  # OpenCV colour maps are BGR
            image[bike] = COLORS["bike_lane"]
        elif name == "lane_direction":
            on = plane > 0
            image[on] = _hue_rgb((plane[on].astype(np.float32) - 1) * (360.0 / 255.0))
        elif name == "lane_available":
            image[lane & (plane == 0)] = COLORS["unavailable"]
            if "lane" not in wanted:
                image[lane & (plane > 0)] = COLORS["lane"]
        elif name in VELOCITY_CHANNELS:
            agent = name.rsplit("_", 1)[0]
            on = raster.channel(agent) > 0
            v = decode_velocity(plane[on])
            level = np.clip(np.abs(v) / 20.0, 0.15, 1.0) * 255
            rgb = np.zeros((len(v), 3), np.float32)
            rgb[:, 0] = np.where(v > 0, level, 0)
            rgb[:, 2] = np.where(v <= 0, level, 0)
            image[on] = rgb.astype(np.uint8)
        else:
            image[plane > 0] = COLORS[name]
    return image
