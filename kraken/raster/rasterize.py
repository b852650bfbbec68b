"""Scene -> Raster: the paper's 17 feature-map channels of one scene at its current step.

The channel order and encodings are in `kraken.raster.channels`, the geometry in
`kraken.raster.config`. Every stage is a function on arrays that writes into the raster's
arrays; `raster_from_scene` chains them. No randomness: a scene gives the same bytes every time.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from kraken.raster import draw
from kraken.raster.channels import (
    MAP_CHANNELS,
    NUM_MAP_CHANNELS,
    NUM_VELOCITY_CHANNELS,
    channel_index,
    encode_direction,
    encode_speed_limit,
    encode_velocity,
)
from kraken.raster.config import DEFAULT_CONFIG, RasterConfig, frame_of, xy_to_uv
from kraken.scene import LaneType, MapFeatureKind, ObjectType, RoadGraph, Scene, Tracks, TrafficSignals

__all__ = [
    "Raster",
    "raster_from_scene",
    "MapPoints",
    "map_points",
    "lane_unavailable",
    "draw_lanes",
    "draw_polygons",
    "draw_stop_signs",
    "draw_agents",
]

LANE, CROSSWALK, SPEED_BUMP, STOP_SIGN, DRIVEWAY = (
    MapFeatureKind.LANE,
    MapFeatureKind.CROSSWALK,
    MapFeatureKind.SPEED_BUMP,
    MapFeatureKind.STOP_SIGN,
    MapFeatureKind.DRIVEWAY,
)
# map[] slots, by name, so the stages below read like the channel table.
_M = {name: channel_index(name).slot for name in MAP_CHANNELS}
# Agent types drawn, with their occupancy slot in map[] and vx slot in velocity[] (vy is next).
AGENT_SLOTS = (
    (ObjectType.VEHICLE, _M["vehicle"], channel_index("vehicle_vx").slot),
    (ObjectType.PEDESTRIAN, _M["pedestrian"], channel_index("pedestrian_vx").slot),
    (ObjectType.CYCLIST, _M["cyclist"], channel_index("cyclist_vx").slot),
)


@dataclasses.dataclass(frozen=True)
class Raster:
    """The feature maps of one scene (channel table: `kraken.raster.channels`).

    Attributes:
      map: uint8 (11, H, W) channels 0-10 (lanes, map features, road area, occupancy).
      velocity: int16 (6, H, W) channels 11-16, agent velocities in units of 0.01 m/s.
      center: float64 (2,) the raster centre (the SDC at the current step), global x, y (m).
      angle: rotation of the raster frame from the global frame, radians (0 unless rotated).
    """

    map: np.ndarray
    velocity: np.ndarray
    center: np.ndarray
    angle: float

    @property
    def size(self) -> int:
        return self.map.shape[-1]

    def channel(self, name: str) -> np.ndarray:
        """The (H, W) plane of channel `name` (a view, in its stored dtype)."""
        c = channel_index(name)
        return getattr(self, c.array)[c.slot]

    def validate(self) -> None:
        """Raises ValueError unless the arrays have the contract's dtypes and shapes."""
        for name, value, dtype, count in (
            ("map", self.map, np.uint8, NUM_MAP_CHANNELS),
            ("velocity", self.velocity, np.int16, NUM_VELOCITY_CHANNELS),
        ):
            if not isinstance(value, np.ndarray) or value.dtype != dtype:
                raise ValueError(
                    f"raster.{name} should be a {np.dtype(dtype)} array, got "
                    f"{getattr(value, 'dtype', type(value).__name__)}"
                )
            if value.ndim != 3 or value.shape[0] != count or value.shape[1] != value.shape[2]:
                raise ValueError(f"raster.{name} should have shape ({count}, H, H), got {value.shape}")
        if self.map.shape[1:] != self.velocity.shape[1:]:
            raise ValueError(
                f"raster.map and raster.velocity should share (H, W), got "
                f"{self.map.shape[1:]} and {self.velocity.shape[1:]}"
            )
        if not isinstance(self.center, np.ndarray) or self.center.shape != (2,) or self.center.dtype != np.float64:
            raise ValueError(
                f"raster.center should be float64 (2,), got {getattr(self.center, 'shape', self.center)!r}"
            )


@dataclasses.dataclass(frozen=True)
class MapPoints:
    """Every roadgraph point in continuous pixel coordinates.

    Attributes:
      uv: float64 (num_points, 2) (u = column, v = row), see `kraken.raster.config`.
      feature: int64 (num_points,) the roadgraph row each point belongs to.
    """

    uv: np.ndarray
    feature: np.ndarray


def map_points(roadgraph: RoadGraph, center: np.ndarray, angle: float, config: RasterConfig) -> MapPoints:
    """Transforms all roadgraph points into pixel coordinates at once."""
    points = roadgraph.points
    feature = np.repeat(np.arange(roadgraph.num_features, dtype=np.int64), points.lengths)
    return MapPoints(xy_to_uv(points.values[:, :2], center, angle, config), feature)


def lane_unavailable(roadgraph: RoadGraph, signals: TrafficSignals, step: int, states: tuple[int, ...]) -> np.ndarray:
    """Which lanes are unavailable at `step` (see "Lane availability" in `channels`).

    Args:
      roadgraph: the map.
      signals: traffic-signal lane states per step.
      step: the step whose states count (the current step).
      states: SignalState codes that make a lane unavailable.

    Returns:
      bool (num_features,): True for lanes with an unavailable state at `step`; a step without
      a signal row leaves every lane available.
    """
    if not 0 <= step < signals.num_steps:
        return np.zeros(roadgraph.num_features, bool)
    a, b = signals.lane.offsets[step], signals.lane.offsets[step + 1]
    red = signals.lane.values[a:b][np.isin(signals.state[a:b], np.array(states, np.int8))]
    return (roadgraph.kind == LANE) & np.isin(roadgraph.id, red)


def draw_lanes(
    out_map: np.ndarray, roadgraph: RoadGraph, pts: MapPoints, unavailable: np.ndarray, config: RasterConfig
) -> None:
    """Writes lane, lane_speed_limit, lane_direction, lane_available and the lanes' road area.

    Args:
      out_map: uint8 (11, H, W), written in place.
      roadgraph: the map.
      pts: its points in pixel coordinates.
      unavailable: bool (num_features,) from `lane_unavailable`.
      config: the raster configuration.
    """
    size = config.size
    is_lane = roadgraph.kind == LANE
    keep = is_lane[pts.feature]
    uv, feature = pts.uv[keep], pts.feature[keep]
    same_next = np.zeros(len(uv), bool)
    same_next[:-1] = feature[1:] == feature[:-1]
    direction = encode_direction(draw.polyline_tangents(uv, same_next))
    speed = encode_speed_limit(roadgraph.speed_limit_mph, roadgraph.type == LaneType.BIKE_LANE)

    # The road area dilates the lane mask; lanes just outside the raster reach into it, so the
    # lane mask is drawn `pad` pixels larger and cropped.
    kernel = draw.disk_kernel(config.lane_width_m / 2.0 / config.resolution)
    pad = kernel.shape[0] // 2
    available = out_map[_M["lane_available"]].reshape(-1)
    red = np.zeros(size * size, bool)  # pixels an unavailable lane touches: 0 once every lane is drawn
    padded = np.zeros((size + 2 * pad, size + 2 * pad), np.uint8)
    for samples, source in draw.densified_chunks(uv, same_next, -1.0 - pad, size + 1.0 + pad):
        flat, kept = draw.points_to_flat(samples, size)
        src = source[kept]
        out_map[_M["lane"]].reshape(-1)[flat] = 1
        out_map[_M["lane_speed_limit"]].reshape(-1)[flat] = speed[feature[src]]
        out_map[_M["lane_direction"]].reshape(-1)[flat] = direction[src]
        available[flat] = 1
        red[flat[unavailable[feature[src]]]] = True
        if pad:
            padded.reshape(-1)[draw.points_to_flat(samples + pad, size + 2 * pad)[0]] = 1
    available[red] = 0

    if pad:
        out_map[_M["road_area"]] = cv2.dilate(padded, kernel)[pad : pad + size, pad : pad + size]
    else:
        out_map[_M["road_area"]] = out_map[_M["lane"]]


def _rows(roadgraph: RoadGraph, pts: MapPoints, kinds: tuple[int, ...]) -> list[np.ndarray]:
    offsets = roadgraph.points.offsets
    return [pts.uv[offsets[i] : offsets[i + 1]] for i in np.flatnonzero(np.isin(roadgraph.kind, kinds))]


def _draw_outline(plane: np.ndarray, rings: list[np.ndarray], size: int) -> None:
    uv, same_next = draw.closed_rings(rings)
    for samples, _ in draw.densified_chunks(uv, same_next, -1.0, size + 1.0):
        plane.reshape(-1)[draw.points_to_flat(samples, size)[0]] = 1


def draw_polygons(out_map: np.ndarray, roadgraph: RoadGraph, pts: MapPoints, config: RasterConfig) -> None:
    """Writes crosswalk and speed-bump outlines and fills them and driveways into road_area.

    Outlines are the closed polygon rings drawn like lanes (densified, one pixel per point).

    Args:
      out_map: uint8 (11, H, W), written in place; road_area must already hold the lanes.
      roadgraph, pts: the map and its points in pixel coordinates.
      config: the raster configuration.
    """
    size = config.size
    crosswalks = _rows(roadgraph, pts, (CROSSWALK,))
    bumps = _rows(roadgraph, pts, (SPEED_BUMP,))
    _draw_outline(out_map[_M["crosswalk"]], crosswalks, size)
    _draw_outline(out_map[_M["speed_bump"]], bumps, size)
    fill = draw.polygons_to_cv(crosswalks + bumps + _rows(roadgraph, pts, (DRIVEWAY,)), size)
    draw.fill_polygons(out_map[_M["road_area"]], fill)


def draw_stop_signs(out_map: np.ndarray, roadgraph: RoadGraph, pts: MapPoints, config: RasterConfig) -> None:
    """Writes a disk of `config.stop_sign_radius_m` around each stop sign (its first point)."""
    offsets = roadgraph.points.offsets
    rows = np.flatnonzero((roadgraph.kind == STOP_SIGN) & (np.diff(offsets) > 0))
    _, flat = draw.disk_pixels(pts.uv[offsets[rows]], config.stop_sign_radius_m / config.resolution, config.size)
    out_map[_M["stop_sign"]].reshape(-1)[flat] = 1


def draw_agents(
    out_map: np.ndarray,
    out_velocity: np.ndarray,
    tracks: Tracks,
    step: int,
    center: np.ndarray,
    angle: float,
    config: RasterConfig,
) -> None:
    """Writes occupancy and velocity of the vehicles, pedestrians and cyclists valid at `step`.

    Args:
      out_map: uint8 (11, H, W), written in place (vehicle, pedestrian, cyclist).
      out_velocity: int16 (6, H, W), written in place.
      tracks: the scene's tracks.
      step: the current step.
      center, angle: the raster frame (see `kraken.raster.config.frame_of`).
      config: the raster configuration.
    """
    rows = np.flatnonzero(tracks.valid[:, step] & np.isin(tracks.object_type, [t for t, _, _ in AGENT_SLOTS]))
    if len(rows) == 0:
        return
    xy = np.stack([tracks.x[rows, step], tracks.y[rows, step]], axis=-1)
    uv = xy_to_uv(xy, center, angle, config)
    half = 0.5 / config.resolution
    heading = tracks.heading[rows, step].astype(np.float64) - angle
    owner, flat = draw.box_pixels(
        uv, tracks.length[rows, step] * half, tracks.width[rows, step] * half, heading, config.size
    )
    vx = tracks.vx[rows, step].astype(np.float64)
    vy = tracks.vy[rows, step].astype(np.float64)
    if angle:
        c, s = np.cos(angle), np.sin(angle)
        vx, vy = c * vx + s * vy, -s * vx + c * vy
    qx, qy = encode_velocity(vx), encode_velocity(vy)
    kind = tracks.object_type[rows][owner]
    for object_type, occupancy_slot, vx_slot in AGENT_SLOTS:
        mine = kind == object_type
        if not mine.any():
            continue
        f, o = flat[mine], owner[mine]
        out_map[occupancy_slot].reshape(-1)[f] = 1
        out_velocity[vx_slot].reshape(-1)[f] = qx[o]
        out_velocity[vx_slot + 1].reshape(-1)[f] = qy[o]


def raster_from_scene(
    scene: Scene, config: RasterConfig = DEFAULT_CONFIG, scene_frame_map: RoadGraph | None = None
) -> Raster:
    """Rasterises a scene at its current step.

    Args:
      scene: a validated scene.
      config: size, resolution, frame and drawing parameters.
      scene_frame_map: the map to draw instead of scene.roadgraph, in the scene frame (x, y
        minus the raster centre): the sample's vector map (kraken.features.vectors), so that the
        raster drawn again from the stored vectors is this one, bit for bit
        (kraken.raster.from_vectors).

    Returns:
      The validated `Raster`: map uint8 (11, size, size), velocity int16 (6, size, size).

    Raises:
      ValueError: the SDC is missing or not valid at the current step.
    """
    center, angle = frame_of(scene, config)
    size, now = config.size, scene.current_time_index
    roadgraph, map_center = (scene.roadgraph, center) if scene_frame_map is None else (scene_frame_map, np.zeros(2))
    out_map = np.zeros((NUM_MAP_CHANNELS, size, size), np.uint8)
    out_velocity = np.zeros((NUM_VELOCITY_CHANNELS, size, size), np.int16)
    pts = map_points(roadgraph, map_center, angle, config)
    unavailable = lane_unavailable(roadgraph, scene.signals, now, config.unavailable_states)
    draw_lanes(out_map, roadgraph, pts, unavailable, config)
    draw_polygons(out_map, roadgraph, pts, config)
    draw_stop_signs(out_map, roadgraph, pts, config)
    draw_agents(out_map, out_velocity, scene.tracks, now, center, angle, config)
    raster = Raster(out_map, out_velocity, center, angle)
    raster.validate()
    return raster
