"""Dataset statistics as a Beam CombineFn over exact integer accumulators.

Every accumulator is a plain JSON object of integers, so merging is exact and associative:
the result does not depend on how a runner splits and merges the work (float sums would differ
in the last bits between runs), and a shard's partial statistics can be stored in its summary
and merged again by a later, resumed run. Floats appear only in `extract_output`.

Accumulator:
    scenes                  int
    agents_by_type          {ObjectType name: agents valid at the current step}
    predict_by_type         {ObjectType name: tracks_to_predict}
    raster_pixels           pixels per channel summed over scenes
    raster_sum, raster_sumsq  per channel, of the stored integer values (velocity in 0.01 m/s)
    bytes                   {member suffix: bytes}
    errors_by_kind          {RecordError kind: count}
    absent_channels         {raster channel: scenes whose input format cannot fill it}; those
                            scenes add nothing to that channel's sums (meta.absent_channels)
    input_formats           {"scenario" / "tf_example": scenes}
    slow_decodes            scenes the decoder read on its pure-Python path (0 for valid input)
    map_features_by_kind    {MapFeatureKind name: features in the vector maps}
    map_points              points of every vector map
"""

from __future__ import annotations

import math

import apache_beam as beam
import numpy as np

from kraken.format.sample import NUM_MAP_CHANNELS, NUM_VELOCITY_CHANNELS, SparseRaster
from kraken.raster import CHANNEL_NAMES
from kraken.scene import MapFeatureKind, ObjectType

__all__ = ["SceneStatsFn", "empty_stats", "merge_stats", "sample_stats", "error_stats", "finalize_stats"]


def empty_stats() -> dict:
    return {
        "scenes": 0,
        "agents_by_type": {},
        "predict_by_type": {},
        "raster_pixels": 0,
        "raster_sum": [0] * len(CHANNEL_NAMES),
        "raster_sumsq": [0] * len(CHANNEL_NAMES),
        "bytes": {},
        "errors_by_kind": {},
        "absent_channels": {},
        "input_formats": {},
        "slow_decodes": 0,
        "map_features_by_kind": {},
        "map_points": 0,
    }


def _add_counts(into: dict, other: dict) -> None:
    for key, value in other.items():
        into[key] = into.get(key, 0) + value


def merge_stats(into: dict, other: dict) -> dict:
    """Adds `other` into `into` (exactly: integers only) and returns `into`."""
    into["scenes"] += other["scenes"]
    into["raster_pixels"] += other["raster_pixels"]
    # .get: summaries written before the count existed (a resumed run) lack it.
    into["slow_decodes"] = into.get("slow_decodes", 0) + other.get("slow_decodes", 0)
    for name in ("agents_by_type", "predict_by_type", "bytes", "errors_by_kind"):
        _add_counts(into[name], other[name])
    into["map_points"] = into.get("map_points", 0) + other.get("map_points", 0)
    for name in ("absent_channels", "input_formats", "map_features_by_kind"):  # absent from older summaries
        _add_counts(into.setdefault(name, {}), other.get(name, {}))
    for name in ("raster_sum", "raster_sumsq"):
        into[name] = [a + b for a, b in zip(into[name], other[name])]
    return into


def _type_counts(types: np.ndarray) -> dict:
    counts = np.bincount(types.astype(np.int64), minlength=len(ObjectType))
    return {ObjectType(t).name: int(c) for t, c in enumerate(counts) if c}


def _channel_sums(index: np.ndarray, value: np.ndarray, channels: int, pixels: int) -> tuple[list[int], list[int]]:
    # A raster's non-zero entries (zeros add nothing), in int64; the flat indices increase, so
    # each channel's entries are one run.
    bounds = np.searchsorted(index, np.arange(channels + 1) * pixels)
    values = value.astype(np.int64)
    sums, sumsqs = [], []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        run = values[lo:hi]
        sums.append(int(run.sum()))
        sumsqs.append(int(np.dot(run, run)))
    return sums, sumsqs


def sample_stats(sample, members: dict[str, bytes]) -> dict:
    """The accumulator of one sample (a kraken.format.Sample; the pipeline's raster is sparse,
    Sample.sparse, a dense one is made so here) and its encoded members."""
    stats = empty_stats()
    stats["scenes"] = 1
    stats["agents_by_type"] = _type_counts(sample.type)
    stats["predict_by_type"] = _type_counts(sample.type[sample.is_predict])
    raster = sample.sparse_raster
    if raster is None and sample.raster_map is not None:  # a dense one counts the same
        raster = SparseRaster.from_dense(sample.raster_map, sample.raster_velocity)
    if raster is not None:
        pixels = raster.size * raster.size
        map_sum, map_sq = _channel_sums(raster.map_index, raster.map_value, NUM_MAP_CHANNELS, pixels)
        vel_sum, vel_sq = _channel_sums(raster.velocity_index, raster.velocity_value, NUM_VELOCITY_CHANNELS, pixels)
        stats["raster_pixels"] = pixels
        stats["raster_sum"] = map_sum + vel_sum
        stats["raster_sumsq"] = map_sq + vel_sq
    if sample.roadgraph is not None:
        kinds = np.bincount(sample.roadgraph.kind.astype(np.int64), minlength=max(MapFeatureKind) + 1)
        stats["map_features_by_kind"] = {MapFeatureKind(k).name: int(c) for k, c in enumerate(kinds) if c}
        stats["map_points"] = sample.roadgraph.num_points
    stats["bytes"] = {suffix: len(data) for suffix, data in members.items()}
    absent = sample.meta.get("absent_channels", [])
    for name in absent:
        i = CHANNEL_NAMES.index(name)
        stats["raster_sum"][i] = stats["raster_sumsq"][i] = 0
    stats["absent_channels"] = {name: 1 for name in absent}
    stats["input_formats"] = {sample.meta.get("input_format", "scenario"): 1}
    return stats


def error_stats(kind: str) -> dict:
    """The accumulator of one dead-lettered record or file."""
    stats = empty_stats()
    stats["errors_by_kind"] = {kind: 1}
    return stats


def finalize_stats(acc: dict) -> dict:
    """stats.json: the counts, plus per-channel mean and standard deviation (float)."""
    channels = {}
    absent = acc.get("absent_channels", {})
    per_scene_pixels = acc["raster_pixels"] // acc["scenes"] if acc["scenes"] else 0
    for name, total, sq in zip(CHANNEL_NAMES, acc["raster_sum"], acc["raster_sumsq"]):
        # A channel's moments are over the scenes that could fill it.
        n = acc["raster_pixels"] - absent.get(name, 0) * per_scene_pixels
        mean = total / n if n else 0.0
        var = max(sq / n - mean * mean, 0.0) if n else 0.0
        channels[name] = {
            "mean": mean,
            "std": math.sqrt(var),
            "sum": total,
            "sumsq": sq,
            "absent_scenes": absent.get(name, 0),
        }
    per_scene = {k: v / acc["scenes"] for k, v in sorted(acc["bytes"].items())} if acc["scenes"] else {}
    return {
        "scenes": acc["scenes"],
        "agents_by_type": dict(sorted(acc["agents_by_type"].items())),
        "tracks_to_predict_by_type": dict(sorted(acc["predict_by_type"].items())),
        "errors_by_kind": dict(sorted(acc["errors_by_kind"].items())),
        "slow_decodes": acc.get("slow_decodes", 0),
        "member_bytes": dict(sorted(acc["bytes"].items())),
        "member_bytes_per_scene": per_scene,
        "raster_pixels_per_channel": acc["raster_pixels"],
        "input_formats": dict(sorted(acc.get("input_formats", {}).items())),
        "absent_channel_scenes": dict(sorted(absent.items())),
        "raster_channels": channels,
        "map_features_by_kind": dict(sorted(acc.get("map_features_by_kind", {}).items())),
        "map_points": acc.get("map_points", 0),
    }


class SceneStatsFn(beam.CombineFn):
    """Combines stats accumulators (`sample_stats`, `error_stats`, or merged ones) into stats.json."""

    def create_accumulator(self) -> dict:
        return empty_stats()

    def add_input(self, acc: dict, stats: dict) -> dict:
        return merge_stats(acc, stats)

    def merge_accumulators(self, accs) -> dict:
        out = empty_stats()
        for acc in accs:
            merge_stats(out, acc)
        return out

    def extract_output(self, acc: dict) -> dict:
        return finalize_stats(acc)
