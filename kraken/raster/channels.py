"""The raster's channel table: order, names, dtypes and the encoding of every channel.

A raster is two arrays (see `kraken.raster.rasterize.Raster`): `map`, uint8 (11, H, W), holds
channels 0-10; `velocity`, int16 (6, H, W), holds channels 11-16. The order is the paper's
("Scene representation") and is fixed; `CHANNEL_NAMES` lists it.

| # | array[i]    | name             | encoding                                                      |
|---|-------------|------------------|---------------------------------------------------------------|
| 0 | map[0]      | lane             | binary: 1 on a lane centre (any lane type)                    |
| 1 | map[1]      | lane_speed_limit | 0 no lane; 1 + round(mph) on vehicle lanes (mph clipped to    |
|   |             |                  | 0..253, so 1 = a lane whose limit is unset/0); 255 bike lane  |
| 2 | map[2]      | lane_direction   | 0 no lane; 1 + round(angle / (2 pi / 255)) mod 255, angle of  |
|   |             |                  | the lane tangent in the raster frame, counter-clockwise from  |
|   |             |                  | +x; decodes to (code - 1) * 2 pi / 255, error <= 0.706 deg    |
| 3 | map[3]      | lane_available   | binary: 1 on a lane centre whose lane is available now (see   |
|   |             |                  | below); 0 off lanes and on unavailable lanes                  |
| 4 | map[4]      | crosswalk        | binary: outline of each crosswalk polygon (a closed polyline) |
| 5 | map[5]      | speed_bump       | binary: outline of each speed-bump polygon                    |
| 6 | map[6]      | road_area        | binary: derived road mask (see below)                         |
| 7 | map[7]      | stop_sign        | binary: disk of `RasterConfig.stop_sign_radius_m` per sign    |
| 8 | map[8]      | vehicle          | binary: boxes of vehicles valid at the current step           |
| 9 | map[9]      | pedestrian       | binary: boxes of pedestrians valid at the current step        |
| 10| map[10]     | cyclist          | binary: boxes of cyclists valid at the current step           |
| 11| velocity[0] | vehicle_vx       | int16: round(v / 0.01 m/s), clipped to +-32767 (+-327.67 m/s),|
| 12| velocity[1] | vehicle_vy       | inside the boxes of that agent type, 0 elsewhere; components  |
| 13| velocity[2] | pedestrian_vx    | along the raster's +x and +y axes; error <= 0.005 m/s         |
| 14| velocity[3] | pedestrian_vy    |                                                               |
| 15| velocity[4] | cyclist_vx       |                                                               |
| 16| velocity[5] | cyclist_vy       |                                                               |

Why the encodings:
- Speed limit: WOMD limits are whole mph (0-45 seen) and bike lanes carry none, so one byte
  holds both the limit and "bike lane" losslessly, and 0 stays "no lane" as in every channel.
  Freeway, surface-street and undefined lanes are all vehicle lanes.
- Direction: 255 codes over the full circle (the lane's travel direction, not just its axis)
  keep 0 free for "no lane"; the bin is 1.41 deg, well inside the 1.5 deg bound.
- Velocity: uint8 cannot hold +-40 m/s to 0.1 m/s; int16 in cm/s can, with room to spare.
  Zero velocity and "no agent" both read 0: the occupancy channel tells them apart.

Lane availability: a lane is unavailable when its traffic-signal state at the current step is
in `RasterConfig.unavailable_states`, by default STOP and ARROW_STOP (a red light or red
arrow: entering is not allowed). CAUTION (yellow) may still be entered and GO is open.
FLASHING_STOP is a stop-sign rule (stop, then proceed), and stop-sign lanes count as available
here (stop signs have their own channel), so it is available too. UNKNOWN gives no information
and lanes without a signal are available, as the paper's "if any" says. Only the current step's
states are used (the paper uses no past signal states). Where an available and an unavailable
lane share a pixel, the pixel is unavailable (the cautious choice).

Road area: WOMD has no road polygons. The mask is the lane-centre mask dilated by a disk of
radius `RasterConfig.lane_width_m / 2` (lane centres drawn at lane width), together with the
filled crosswalk, speed-bump and driveway polygons. Road lines and road edges are not used:
they are open polylines that do not close into polygons reliably.

Overlaps: where features or agents of one channel share a pixel, the one later in map-feature
(or track) order, and later along its polyline, writes last and its value is kept.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = [
    "Channel",
    "CHANNELS",
    "CHANNEL_NAMES",
    "MAP_CHANNELS",
    "VELOCITY_CHANNELS",
    "NUM_MAP_CHANNELS",
    "NUM_VELOCITY_CHANNELS",
    "SPEED_NONE",
    "SPEED_BIKE_LANE",
    "SPEED_MAX_MPH",
    "DIRECTION_NONE",
    "DIRECTION_STEP_RAD",
    "VELOCITY_UNIT_MPS",
    "VELOCITY_MAX_CODE",
    "channel_index",
    "encode_speed_limit",
    "decode_speed_limit",
    "encode_direction",
    "decode_direction",
    "encode_velocity",
    "decode_velocity",
]

SPEED_NONE = 0
SPEED_BIKE_LANE = 255
SPEED_MAX_MPH = 253  # vehicle codes are 1..254

DIRECTION_NONE = 0
DIRECTION_STEP_RAD = 2.0 * math.pi / 255.0

VELOCITY_UNIT_MPS = 0.01
VELOCITY_MAX_CODE = 32767  # symmetric: -32768 is never written


@dataclasses.dataclass(frozen=True)
class Channel:
    """One raster channel.

    Attributes:
      index: position in the full 17-channel order.
      name: the channel's name.
      array: "map" (uint8) or "velocity" (int16): which `Raster` array holds it.
      slot: index inside that array.
      dtype: numpy dtype name of that array.
      encoding: "binary", "code" (see the module docstring) or "fixed" (value = code * scale).
      scale: the unit of one code step for "fixed" channels (m/s), else None.
      description: one line for people.
    """

    index: int
    name: str
    array: str
    slot: int
    dtype: str
    encoding: str
    scale: float | None
    description: str


def _table() -> tuple[Channel, ...]:
    rows = [
        ("lane", "binary", "lane centre, any lane type"),
        ("lane_speed_limit", "code", "0 none, 1 + round(mph) vehicle lane, 255 bike lane"),
        ("lane_direction", "code", "0 none, 1 + round(angle / (2 pi / 255)) mod 255"),
        ("lane_available", "binary", "lane centre whose signal at the current step allows entry"),
        ("crosswalk", "binary", "crosswalk polygon outline"),
        ("speed_bump", "binary", "speed-bump polygon outline"),
        ("road_area", "binary", "lanes dilated to lane width plus crosswalks, bumps, driveways"),
        ("stop_sign", "binary", "disk around each stop sign"),
        ("vehicle", "binary", "vehicle boxes at the current step"),
        ("pedestrian", "binary", "pedestrian boxes at the current step"),
        ("cyclist", "binary", "cyclist boxes at the current step"),
    ]
    table = [Channel(i, n, "map", i, "uint8", e, None, d) for i, (n, e, d) in enumerate(rows)]
    for k, (agent, axis) in enumerate((a, x) for a in ("vehicle", "pedestrian", "cyclist") for x in "xy"):
        table.append(
            Channel(
                len(rows) + k,
                f"{agent}_v{axis}",
                "velocity",
                k,
                "int16",
                "fixed",
                VELOCITY_UNIT_MPS,
                f"{agent} velocity along +{axis}, m/s",
            )
        )
    return tuple(table)


CHANNELS: tuple[Channel, ...] = _table()
CHANNEL_NAMES: tuple[str, ...] = tuple(c.name for c in CHANNELS)
MAP_CHANNELS: tuple[str, ...] = tuple(c.name for c in CHANNELS if c.array == "map")
VELOCITY_CHANNELS: tuple[str, ...] = tuple(c.name for c in CHANNELS if c.array == "velocity")
NUM_MAP_CHANNELS = len(MAP_CHANNELS)
NUM_VELOCITY_CHANNELS = len(VELOCITY_CHANNELS)


def channel_index(name: str) -> Channel:
    """The `Channel` called `name`; raises ValueError listing the known names otherwise."""
    for channel in CHANNELS:
        if channel.name == name:
            return channel
    raise ValueError(f"channel should be one of {', '.join(CHANNEL_NAMES)}; got {name!r}")


def encode_speed_limit(mph: np.ndarray, is_bike: np.ndarray) -> np.ndarray:
    """Speed-limit codes of lanes.

    Args:
      mph: float (n,) speed limits in mph; negative or non-finite values count as 0.
      is_bike: bool (n,) whether each lane is a bike lane.

    Returns:
      uint8 (n,): 1 + round(clip(mph, 0, 253)) for vehicle lanes, 255 for bike lanes.
    """
    mph = np.nan_to_num(np.asarray(mph, np.float64), nan=0.0, posinf=SPEED_MAX_MPH, neginf=0.0)
    codes = (1 + np.rint(np.clip(mph, 0, SPEED_MAX_MPH))).astype(np.uint8)
    return np.where(np.asarray(is_bike, bool), np.uint8(SPEED_BIKE_LANE), codes)


def decode_speed_limit(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverts `encode_speed_limit`.

    Args:
      codes: uint8 (...) lane_speed_limit values.

    Returns:
      (mph float32 (...), 0 where not a vehicle lane; is_vehicle_lane bool; is_bike_lane bool).
    """
    codes = np.asarray(codes)
    vehicle = (codes != SPEED_NONE) & (codes != SPEED_BIKE_LANE)
    mph = np.where(vehicle, codes.astype(np.float32) - 1, np.float32(0))
    return mph.astype(np.float32), vehicle, codes == SPEED_BIKE_LANE


def encode_direction(angle: np.ndarray) -> np.ndarray:
    """Direction codes 1..255 of angles in radians (any range; counter-clockwise from +x).

    Args:
      angle: float (...) radians.

    Returns:
      uint8 (...): 1 + round(angle / DIRECTION_STEP_RAD) mod 255.
    """
    steps = np.rint(np.asarray(angle, np.float64) / DIRECTION_STEP_RAD).astype(np.int64)
    return (1 + np.mod(steps, 255)).astype(np.uint8)


def decode_direction(codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverts `encode_direction`.

    Args:
      codes: uint8 (...) lane_direction values.

    Returns:
      (angle float32 (...) radians in [0, 2 pi), 0 where no lane; valid bool (...)).
    """
    codes = np.asarray(codes)
    valid = codes != DIRECTION_NONE
    angle = np.where(valid, (codes.astype(np.float64) - 1) * DIRECTION_STEP_RAD, 0.0)
    return angle.astype(np.float32), valid


def encode_velocity(v: np.ndarray) -> np.ndarray:
    """int16 codes of velocity components in m/s (unit VELOCITY_UNIT_MPS, clipped, NaN -> 0)."""
    v = np.nan_to_num(np.asarray(v, np.float64), nan=0.0)
    codes = np.clip(np.rint(v / VELOCITY_UNIT_MPS), -VELOCITY_MAX_CODE, VELOCITY_MAX_CODE)
    return codes.astype(np.int16)


def decode_velocity(codes: np.ndarray) -> np.ndarray:
    """float32 m/s of int16 velocity codes."""
    return (np.asarray(codes, np.float32) * np.float32(VELOCITY_UNIT_MPS)).astype(np.float32)
