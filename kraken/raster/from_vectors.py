"""Sample -> its raster drawn again from what the sample stores: the vector map and the agents.

    from kraken.raster.from_vectors import raster_from_sample_vectors
    raster = raster_from_sample_vectors(sample)   # a kraken.raster.Raster

The drawing is `raster_from_scene`'s, stage for stage (`map_points`, `lane_unavailable`,
`draw_lanes`, `draw_polygons`, `draw_stop_signs`, `draw_agents`): the map from the sample's
vector map in the scene frame (the raster centre is (0, 0), the rotation meta["raster_angle"]),
lane availability from the last row of `sample.signals` (the current step), and the agent boxes
and velocities from the sample's `current` rows.

The featurizer draws the stored raster's map from the same scene-frame, 1 cm vector map
(kraken.features.sample), so the map channels come out bit for bit. The agent channels are
drawn from the float32 scene-frame poses where the featurizer used the float64 global tracks:
the float32 rounding moves a box by under 2e-5 m (0.00003 px), and they agree bit for bit on
every scene tested (tests/kraken/raster/test_from_vectors.py); a box edge that close to a pixel
centre could in principle differ by that pixel.
"""

from __future__ import annotations

import numpy as np

from kraken.raster.channels import MAP_CHANNELS, NUM_MAP_CHANNELS, NUM_VELOCITY_CHANNELS, channel_index
from kraken.raster.config import RasterConfig
from kraken.raster.rasterize import (
    AGENT_SLOTS,
    Raster,
    draw_agents,
    draw_lanes,
    draw_polygons,
    draw_stop_signs,
    lane_unavailable,
    map_points,
)
from kraken.scene import Tracks

__all__ = ["ROADGRAPH_CHANNELS", "raster_from_sample_vectors", "tracks_from_sample"]

# The map[] channels drawn from the roadgraph and signals (the rest of map[] are agent boxes).
ROADGRAPH_CHANNELS: tuple[str, ...] = tuple(
    name for name in MAP_CHANNELS if channel_index(name).slot not in {slot for _, slot, _ in AGENT_SLOTS}
)


def tracks_from_sample(sample) -> Tracks:
    """The sample's agents at the current step as one-step Tracks in the scene frame.

    Args:
      sample: a kraken.format.Sample.

    Returns:
      Tracks with num_steps 1: x, y, heading, vx, vy, length, width, height from
      `sample.current`, z 0, every agent valid.
    """
    current = sample.current
    column = {
        name: current[:, [i]] for i, name in enumerate(("x", "y", "heading", "vx", "vy", "length", "width", "height"))
    }
    tracks = Tracks(
        id=sample.id,
        object_type=sample.type,
        x=column["x"].astype(np.float64),
        y=column["y"].astype(np.float64),
        z=np.zeros((len(current), 1)),
        **{name: column[name] for name in Tracks.FLOAT32_FIELDS},
        valid=np.ones((len(current), 1), bool),
    )
    tracks.validate()
    return tracks


def raster_from_sample_vectors(sample, config: RasterConfig | None = None) -> Raster:
    """Draws all 17 raster channels again from a sample's vector map and agent arrays.

    Args:
      sample: a kraken.format.Sample holding vectors (meta.contents has "vectors").
      config: the drawing parameters the sample was made with; its geometry must be the
        sample's. None: the sample's geometry with the default lane width, stop-sign radius and
        unavailable states (meta records the geometry only, not those).

    Returns:
      The validated Raster: map uint8 (11, S, S), velocity int16 (6, S, S), centre
      meta["origin"] and angle meta["raster_angle"].

    Raises:
      ValueError: the sample holds no vector map, or `config` has another geometry.
    """
    geometry = sample.geometry
    if config is None:
        config = RasterConfig(size=geometry.size, resolution=geometry.resolution, rotate_to_sdc=geometry.rotate_to_sdc)
    if config.geometry != geometry:
        raise ValueError(f"config should have the sample's raster geometry {geometry}, got {config.geometry}")
    if sample.roadgraph is None or sample.signals is None:
        raise ValueError(
            f"sample {sample.scenario_id} should hold a vector map to draw from, "
            f"got meta.contents {list(sample.contents)}"
        )
    size, angle = config.size, float(sample.meta["raster_angle"])
    center = np.zeros(2)  # the scene frame's origin is the raster centre
    out_map = np.zeros((NUM_MAP_CHANNELS, size, size), np.uint8)
    out_velocity = np.zeros((NUM_VELOCITY_CHANNELS, size, size), np.int16)
    roadgraph, signals = sample.roadgraph, sample.signals
    pts = map_points(roadgraph, center, angle, config)
    unavailable = lane_unavailable(roadgraph, signals, signals.num_steps - 1, config.unavailable_states)
    draw_lanes(out_map, roadgraph, pts, unavailable, config)
    draw_polygons(out_map, roadgraph, pts, config)
    draw_stop_signs(out_map, roadgraph, pts, config)
    draw_agents(out_map, out_velocity, tracks_from_sample(sample), 0, center, angle, config)
    raster = Raster(out_map, out_velocity, np.asarray(sample.meta["origin"], np.float64), angle)
    raster.validate()
    return raster
