"""Statistics accumulators merge exactly, in any order."""

from __future__ import annotations

import types

import numpy as np
import pytest

from kraken.format.sample import SparseRaster
from pipelines.stats import SceneStatsFn, empty_stats, error_stats, finalize_stats, merge_stats, sample_stats

pytestmark = pytest.mark.etl


def _sample(seed, input_format="scenario", absent=()):
    rng = np.random.default_rng(seed)
    raster_map = (rng.random((11, 8, 8)) < 0.1).astype(np.uint8) * rng.integers(1, 255, (11, 8, 8)).astype(np.uint8)
    velocity = rng.integers(-3000, 3000, (6, 8, 8)).astype(np.int16) * (rng.random((6, 8, 8)) < 0.1)
    velocity = velocity.astype(np.int16)
    return types.SimpleNamespace(
        raster_map=raster_map,  # for the numpy reference; sample_stats reads the sparse form
        raster_velocity=velocity,
        sparse_raster=SparseRaster.from_dense(raster_map, velocity),
        type=np.array([1, 1, 2, 3], np.int8),
        is_predict=np.array([1, 0, 1, 0], bool),
        meta={"input_format": input_format, "absent_channels": list(absent)},
        roadgraph=None,
    )


def test_sample_stats_match_numpy():
    samples = [_sample(i) for i in range(5)]
    fn = SceneStatsFn()
    acc = fn.create_accumulator()
    for s in samples:
        acc = fn.add_input(acc, sample_stats(s, {"raster.ktb": b"xx"}))
    acc = fn.add_input(acc, error_stats("bad_crc"))
    out = fn.extract_output(acc)
    stack = np.concatenate(
        [np.concatenate([s.raster_map, s.raster_velocity]).astype(np.float64)[None] for s in samples]
    )
    mean = stack.mean(axis=(0, 2, 3))
    std = stack.std(axis=(0, 2, 3))
    names = list(out["raster_channels"])
    from kraken.raster import CHANNEL_NAMES

    assert names == list(CHANNEL_NAMES)  # the raster's channel order, not sorted, none missing
    for i, name in enumerate(CHANNEL_NAMES):
        assert out["raster_channels"][name]["mean"] == pytest.approx(mean[i])
        assert out["raster_channels"][name]["std"] == pytest.approx(std[i])
    assert out["scenes"] == 5
    assert out["agents_by_type"] == {"CYCLIST": 5, "PEDESTRIAN": 5, "VEHICLE": 10}
    assert out["tracks_to_predict_by_type"] == {"PEDESTRIAN": 5, "VEHICLE": 5}
    assert out["errors_by_kind"] == {"bad_crc": 1}
    assert out["member_bytes"] == {"raster.ktb": 10}


def test_merging_in_any_grouping_gives_identical_results():
    parts = [sample_stats(_sample(i), {"m": b"x" * i}) for i in range(6)]
    one = empty_stats()
    for p in parts:
        merge_stats(one, p)
    fn = SceneStatsFn()
    left = fn.merge_accumulators([fn.merge_accumulators(parts[:2]), fn.merge_accumulators(parts[2:])])
    right = fn.merge_accumulators([fn.merge_accumulators(parts[4:]), parts[3], fn.merge_accumulators(parts[:3])])
    assert finalize_stats(one) == finalize_stats(left) == finalize_stats(right)


def test_a_channel_absent_in_some_scenes_has_its_moments_over_the_others():
    from kraken.raster import CHANNEL_NAMES

    samples = [_sample(0), _sample(1), _sample(2, "tf_example", ["lane_speed_limit"])]
    acc = empty_stats()
    for s in samples:
        merge_stats(acc, sample_stats(s, {}))
    out = finalize_stats(acc)
    i = CHANNEL_NAMES.index("lane_speed_limit")
    present = np.stack([s.raster_map[i].astype(np.float64) for s in samples[:2]])
    assert out["raster_channels"]["lane_speed_limit"]["mean"] == pytest.approx(present.mean())
    assert out["raster_channels"]["lane_speed_limit"]["std"] == pytest.approx(present.std())
    assert out["raster_channels"]["lane_speed_limit"]["absent_scenes"] == 1
    lane = np.stack([s.raster_map[0].astype(np.float64) for s in samples])
    assert out["raster_channels"]["lane"]["mean"] == pytest.approx(lane.mean())
    assert out["absent_channel_scenes"] == {"lane_speed_limit": 1}
    assert out["input_formats"] == {"scenario": 2, "tf_example": 1}
    # Accumulators of older runs (without the new keys) still merge.
    old = sample_stats(_sample(3), {})
    del old["absent_channels"], old["input_formats"]
    assert merge_stats(acc, old)["scenes"] == 4


def test_a_dense_raster_counts_as_its_sparse_form():
    sparse = _sample(4)
    dense = types.SimpleNamespace(**{**vars(sparse), "sparse_raster": None})
    assert sample_stats(dense, {}) == sample_stats(sparse, {})
    assert sample_stats(dense, {})["raster_sum"] != [0] * len(sample_stats(dense, {})["raster_sum"])
