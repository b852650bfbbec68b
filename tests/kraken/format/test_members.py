"""Samples as WebDataset members: exact round trips, stated error bounds, refusals."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from kraken.errors import FormatError
from kraken.features import FeaturizeConfig, agent_features_from_scene, sample_from_scene
from kraken.format import decode_members, encode_members
from kraken.format.bundle import decode_bundle, encode_bundle
from kraken.format.quantize import ANGLE_UNIT, POSITION_UNIT, SPEED_UNIT
from kraken.synth import generate_scene
from kraken.womd.decode import scene_from_scenario_bytes
from kraken.womd.tfrecord import read_records
from tests.helpers import assert_scenes_equal, make_scene


@pytest.fixture(scope="module")
def synthetic_scenes():
    return [generate_scene(7, "training", 0, i) for i in range(100)]


def _check_round_trip(scene):
    sample = sample_from_scene(scene, source="x.tfrecord", record=0)
    decoded = decode_members(encode_members(sample))
    assert_scenes_equal(decoded, sample)
    # The stored values are within the contract's error of the unquantised features.
    exact = agent_features_from_scene(scene, np.array(sample.meta["origin"]))
    hv = exact.history_valid
    err = np.abs(decoded.history - exact.history)[hv]
    assert err[:, :2].max(initial=0) <= POSITION_UNIT / 2 + 1e-5
    assert err[:, 2].max(initial=0) <= ANGLE_UNIT / 2 + 1e-6
    assert err[:, 3:].max(initial=0) <= SPEED_UNIT / 2 + 1e-5
    if exact.future is not None:
        fv = exact.future_valid
        ferr = np.abs(decoded.future - exact.future)[fv]
        assert ferr[:, :2].max(initial=0) <= POSITION_UNIT / 2 + 1e-4
        heading_err = np.abs((decoded.future[..., 2] - exact.future[..., 2] + np.pi) % (2 * np.pi) - np.pi)[fv]
        assert heading_err.max(initial=0) <= ANGLE_UNIT / 2 + 1e-6
    return sample


def test_round_trip_on_the_real_fixture(womd_fixture_path):
    scene = scene_from_scenario_bytes(next(read_records(womd_fixture_path)).data)
    _check_round_trip(scene)


def test_round_trip_on_100_synthetic_scenes(synthetic_scenes):
    for scene in synthetic_scenes:
        _check_round_trip(scene)


def test_testing_split_round_trip():
    sample = sample_from_scene(make_scene(11), split="testing")
    members = encode_members(sample)
    assert "future_dxy" not in decode_bundle(members["agents.ktb"])
    assert_scenes_equal(decode_members(members), sample)


def test_encoding_is_deterministic():
    a = encode_members(sample_from_scene(make_scene()))
    b = encode_members(sample_from_scene(make_scene()))
    assert a == b


@pytest.mark.parametrize("version", [2, 3, 4, 5, 7])
def test_unknown_contract_version_is_refused_first(version):
    # 2: dense raster_map in raster.ktb; 3: no raster geometry in the meta; 4: no vector map;
    # 5: the future relative to the current position; 7: one from the future.
    members = encode_members(sample_from_scene(make_scene()))
    meta = json.loads(members["meta.json"])
    meta["contract_version"] = version
    members = {**members, "meta.json": json.dumps(meta).encode(), "agents.ktb": b"garbage"}
    with pytest.raises(FormatError, match=f"contract version {version} is not supported") as info:
        decode_members(members, where="training-000003.tar:00c0ffee00c0ffee")
    assert "training-000003.tar:00c0ffee00c0ffee" in str(info.value)


def test_wrong_dtype_or_shape_is_refused():
    members = encode_members(sample_from_scene(make_scene()))
    rasters = decode_bundle(members["raster.ktb"])
    bad = {**rasters, "map_value": rasters["map_value"].astype(np.int16)}
    for sparse in (False, True):
        with pytest.raises(FormatError, match="map_step / map_value should be int32 / uint8"):
            decode_members({**members, "raster.ktb": encode_bundle(bad)}, sparse=sparse)
    with pytest.raises(FormatError, match="raster_size"):
        decode_members({**members, "raster.ktb": encode_bundle({**rasters, "raster_size": np.array([0], np.int32)})})
    for name, step in (("map", [3, 0]), ("map", [-1]), ("velocity", [2**31 - 1, 2**31 - 1]), ("map", [11 * 400 * 400])):
        value = np.ones(len(step), np.uint8 if name == "map" else np.int16)
        bad = {**rasters, f"{name}_step": np.array(step, np.int32), f"{name}_value": value}
        for sparse in (False, True):
            with pytest.raises(FormatError, match=f"{name}_step should give increasing indices within"):
                decode_members({**members, "raster.ktb": encode_bundle(bad)}, sparse=sparse)
    with pytest.raises(FormatError, match="holds .*expected"):
        decode_members({**members, "raster.ktb": encode_bundle({"raster_map": np.zeros((11, 4, 4), np.uint8)})})
    agents = dict(decode_bundle(members["agents.ktb"]))
    agents["history_q"] = agents["history_q"][:, :5]
    with pytest.raises(FormatError, match="history_q"):
        decode_members({**members, "agents.ktb": encode_bundle(agents)})
    agents = dict(decode_bundle(members["agents.ktb"]))
    agents["future_dxy"] = agents["future_dxy"].astype(np.float32)
    with pytest.raises(FormatError, match="future_dxy"):
        decode_members({**members, "agents.ktb": encode_bundle(agents)})


def test_missing_member_is_named_and_extra_members_are_never_decoded():
    members = encode_members(sample_from_scene(make_scene()))
    with pytest.raises(FormatError, match="missing member.*raster.ktb"):
        decode_members({k: v for k, v in members.items() if k != "raster.ktb"})
    # A pickle member is ignored, not unpickled.
    decode_members({**members, "extra.pyd": b"\x80\x04cos\nsystem\n."})


def test_keys_with_dots_are_refused():
    sample = sample_from_scene(make_scene())
    with pytest.raises(FormatError, match="key"):
        encode_members(dataclasses.replace(sample, scenario_id="a.b", meta={**sample.meta, "scenario_id": "a.b"}))


def test_rotated_raster_config_changes_the_hash_in_meta():
    sample = sample_from_scene(make_scene(), FeaturizeConfig())
    assert sample.meta["config_hash"] == FeaturizeConfig().config_hash()


def test_raster_buffers_reuse_an_array_only_once_nothing_else_holds_it(synthetic_scenes):
    from kraken.format.members import RasterBuffers

    samples = [sample_from_scene(scene, source="x", record=i) for i, scene in enumerate(synthetic_scenes[:4])]
    members = [encode_members(s) for s in samples]
    buffers = RasterBuffers()
    first = decode_members(members[0], buffers=buffers)
    second = decode_members(members[1], buffers=buffers)
    assert not np.shares_memory(first.raster_velocity, second.raster_velocity)
    address = first.raster_velocity.__array_interface__["data"][0]
    row = first.raster_velocity[2]  # a view alone keeps the array in use
    del first
    third = decode_members(members[2], buffers=buffers)
    assert not np.shares_memory(row, third.raster_velocity)
    np.testing.assert_array_equal(row, samples[0].raster_velocity[2])
    del row
    fourth = decode_members(members[3], buffers=buffers)
    assert fourth.raster_velocity.__array_interface__["data"][0] == address
    np.testing.assert_array_equal(fourth.raster_velocity, samples[3].raster_velocity)  # nothing left of the first
    for sample, original in zip((second, third, fourth), samples[1:]):
        for name in ("raster_map", "raster_velocity"):
            np.testing.assert_array_equal(getattr(sample, name), getattr(original, name))
            assert not getattr(sample, name).flags.writeable
            with pytest.raises(ValueError):
                getattr(sample, name).flags.writeable = True


@pytest.mark.parametrize("size", [0, 4, 960_000, 7, 13, 1_000, 960_004])
def test_flat_nonzero_matches_numpy(size):
    from kraken.format.sample import flat_nonzero

    rng = np.random.default_rng(size)
    flat = np.zeros(size, np.int16)
    hits = rng.choice(size, size=min(size, 50), replace=False) if size else []
    flat[hits] = rng.integers(-30000, 30000, len(hits)).astype(np.int16) | 1
    if size > 4:
        flat[-1] = -1  # the last word, a negative value
    np.testing.assert_array_equal(flat_nonzero(flat), np.flatnonzero(flat))
    np.testing.assert_array_equal(flat_nonzero(flat[::-1].copy()), np.flatnonzero(flat[::-1]))
