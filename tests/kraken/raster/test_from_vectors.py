"""Sample -> raster again from its vector map and agents (kraken/raster/from_vectors.py): bit for
bit the stored raster, on the real record and synthetic scenes of several seeds, both raster
frames; the vector map holds everything the map channels need."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from kraken.features import FeaturizeConfig, sample_from_scene
from kraken.raster import CHANNELS, MAP_CHANNELS, RasterConfig, channel_index
from kraken.raster.from_vectors import ROADGRAPH_CHANNELS, raster_from_sample_vectors, tracks_from_sample
from kraken.synth import generate_scene
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.tfrecord import read_records
from tests.helpers import make_scene

SYNTH_SEEDS = (0, 1, 2, 3)


@pytest.fixture(params=["womd", *(f"synth-{s}" for s in SYNTH_SEEDS)])
def scene(request):
    if request.param == "womd":
        path = request.getfixturevalue("womd_fixture_path")
        return scene_from_scenario_bytes(next(iter(read_records(str(path)))).data)
    return generate_scene(int(request.param.split("-")[1]), "training", 0, 0)


def _config(rotate: bool) -> FeaturizeConfig:
    return FeaturizeConfig(raster=RasterConfig(rotate_to_sdc=rotate))


def _planes(raster_map, raster_velocity) -> dict[str, np.ndarray]:
    arrays = {"map": raster_map, "velocity": raster_velocity}
    return {c.name: arrays[c.array][c.slot] for c in CHANNELS}


def test_roadgraph_channels_are_the_map_channels_without_the_agent_boxes():
    assert MAP_CHANNELS[: channel_index("vehicle").slot] == ROADGRAPH_CHANNELS
    assert "stop_sign" in ROADGRAPH_CHANNELS and "vehicle" not in ROADGRAPH_CHANNELS


@pytest.mark.parametrize("rotate", [False, True])
def test_a_map_on_the_cm_grid_redraws_bit_for_bit(rotate):
    # make_scene's points are multiples of 0.5 m from a whole-metre origin: rounding to 1 cm
    # keeps them, so nothing may differ.
    sample = sample_from_scene(make_scene(), _config(rotate))
    raster = raster_from_sample_vectors(sample, _config(rotate).raster)
    assert np.array_equal(raster.map, sample.raster_map)
    assert np.array_equal(raster.velocity, sample.raster_velocity)
    assert raster.center.tolist() == sample.meta["origin"] and raster.angle == sample.meta["raster_angle"]


@pytest.mark.parametrize("rotate", [False, True])
def test_the_raster_drawn_again_from_the_stored_vectors_is_the_stored_raster(scene, rotate):
    from kraken.format import decode_members, encode_members

    config = _config(rotate)
    sample = decode_members(encode_members(sample_from_scene(scene, config)))  # what a shard holds
    redrawn = raster_from_sample_vectors(sample, config.raster)
    stored = _planes(sample.raster_map, sample.raster_velocity)
    for name, plane in _planes(redrawn.map, redrawn.velocity).items():
        assert np.array_equal(plane, stored[name]), f"{name}: {int((plane != stored[name]).sum())} pixels differ"


def test_lane_availability_reads_the_last_signal_row():
    # make_scene's light on lane 100 turns red at step 40: with the current step there, the
    # redrawn lane_available drops lane 100 as the stored raster does.
    scene = dataclasses.replace(make_scene(), current_time_index=45)
    sample = sample_from_scene(scene)
    redrawn = raster_from_sample_vectors(sample)
    slot = channel_index("lane_available").slot
    assert np.array_equal(redrawn.map[slot], sample.raster_map[slot])
    assert (redrawn.map[channel_index("lane").slot] > redrawn.map[slot]).any()


def test_tracks_from_sample_hold_the_current_row():
    sample = sample_from_scene(make_scene())
    tracks = tracks_from_sample(sample)
    assert tracks.num_tracks == sample.num_agents and tracks.num_steps == 1 and tracks.valid.all()
    assert np.array_equal(tracks.x[:, 0], sample.current[:, 0])
    assert np.array_equal(tracks.heading[:, 0], sample.current[:, 2])


def test_a_sample_without_vectors_or_another_geometry_is_refused():
    from kraken.features import ContentsConfig

    sample = sample_from_scene(make_scene(), FeaturizeConfig(contents=ContentsConfig(vectors=False)))
    with pytest.raises(ValueError, match="vector map"):
        raster_from_sample_vectors(sample)
    with pytest.raises(ValueError, match="geometry"):
        raster_from_sample_vectors(sample_from_scene(make_scene()), RasterConfig(size=200))
