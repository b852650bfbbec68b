"""A Sample as WebDataset members, and back.

A sample is three or four tar members named `<key>.<suffix>` with key = scenario id:
    <key>.meta.json    UTF-8 JSON object, keys sorted (Sample.meta)
    <key>.raster.ktb   KTB1 bundle (kraken.format.bundle): the raster as its non-zero entries
                       (contract v3): raster_size (int32 (1,), S), then for the map (11, S, S)
                       and the velocity (6, S, S) arrays map_step / velocity_step (int32, the
                       steps between increasing flat indices, the first from 0) and map_value
                       (uint8) / velocity_value (int16). The map is ~3 % non-zero, the velocity
                       ~0.1 %: the entries compress smaller than the dense planes and
                       decompress 3-6x faster, and they are the form a batch carries to the
                       device (kraken.data) without ever being made dense on the way
    <key>.agents.ktb   KTB1 bundle: the agent arrays, with history and future in fixed point
                       (kraken.format.quantize: history_q, future_dxy, future_heading; the
                       future arrays only when the split has a future)
    <key>.map.ktb      KTB1 bundle: the vector map (kraken.format.vector_map), contract v5
raster.ktb is there when meta.contents holds "rasters", map.ktb when it holds "vectors".
`current`, `history_q`, `velocity_step` and `velocity_value` are byte-shuffled inside the
bundles; everything is zstd level 3.
"""

from __future__ import annotations

import collections
import json
import sys
from typing import Any

import numpy as np

from kraken.errors import FormatError
from kraken.format.bundle import decode_bundle, encode_bundle
from kraken.format.quantize import dequantize_future, dequantize_history, quantize_future, quantize_history
from kraken.format.sample import (
    AGENT_ARRAYS,
    CONTRACT_VERSION,
    NUM_MAP_CHANNELS,
    NUM_VELOCITY_CHANNELS,
    Sample,
    SparseRaster,
)
from kraken.format.vector_map import MAP_POINT_ARRAYS, map_from_stored, map_points_from_stored, stored_map

__all__ = [
    "MEMBER_SUFFIXES",
    "required_members",
    "encode_members",
    "decode_members",
    "wds_decoder",
    "decode_meta",
    "check_key",
    "stored_agents",
    "agents_from_stored",
    "stored_raster",
    "raster_from_stored",
    "sparse_from_stored",
    "dense_from_sparse",
    "STORED_AGENT_ARRAYS",
    "STORED_RASTER_ARRAYS",
    "RasterBuffers",
]

MEMBER_SUFFIXES = ("meta.json", "raster.ktb", "agents.ktb", "map.ktb")
# Shuffled in map.ktb: the arrays where it saves most (1.5 KB on the real scene); each shuffled
# array costs a decode a copy per byte plane, and the other 20 would save 0.9 KB together.
_MAP_SHUFFLED = ("id", "point_jump_cm", "left_neighbors", "right_neighbors", "left_boundaries", "right_boundaries")


def required_members(meta: dict) -> tuple[str, ...]:
    """The member suffixes a sample with this meta has: meta.json and agents.ktb, raster.ktb when
    meta.contents holds "rasters", map.ktb when it holds "vectors"."""
    contents: list = meta["contents"] if isinstance(meta.get("contents"), list) else []
    return tuple(
        s
        for s in MEMBER_SUFFIXES
        if s in ("meta.json", "agents.ktb")
        or (s == "raster.ktb" and "rasters" in contents)
        or (s == "map.ktb" and "vectors" in contents)
    )


# Shuffling helps zstd on these two; the future increments compress as well unshuffled, and
# unshuffling them cost more decode time than the bytes it saved.
_SHUFFLED = ("current", "history_q")
# What agents.ktb stores in place of the Sample's float history and future.
STORED_AGENT_ARRAYS = (
    "track_index",
    "id",
    "type",
    "is_sdc",
    "is_predict",
    "is_interest",
    "difficulty",
    "current",
    "history_q",
    "history_valid",
    "future_dxy",
    "future_heading",
    "future_valid",
)


def check_key(key: str) -> str:
    """WebDataset splits member names at the first dot of the base name: keys must not hold one."""
    if not key or "." in key or "/" in key:
        raise FormatError(f"sample key should be non-empty without '.' or '/', got {key!r}")
    return key


def encode_members(sample: Sample, *, level: int = 3) -> dict[str, bytes]:
    """The sample's members, suffix -> bytes (see the module docstring)."""
    sample.validate()
    check_key(sample.scenario_id)
    members = {"meta.json": json.dumps(sample.meta, sort_keys=True, separators=(",", ":")).encode()}
    if sample.has_rasters:
        members["raster.ktb"] = encode_bundle(stored_raster(sample), shuffle=_RASTER_SHUFFLED, level=level)
    members["agents.ktb"] = encode_bundle(stored_agents(sample), shuffle=_SHUFFLED, level=level)
    if sample.roadgraph is not None and sample.signals is not None:  # validated: exactly when it has vectors
        members["map.ktb"] = encode_bundle(
            stored_map(sample.roadgraph, sample.signals), shuffle=_MAP_SHUFFLED, level=level
        )
    return members


def decode_meta(data: bytes, where: str = "meta.json") -> dict:
    try:
        meta = json.loads(data)
    except (ValueError, UnicodeDecodeError) as err:
        raise FormatError(f"{where}: not JSON ({err})") from None
    if not isinstance(meta, dict):
        raise FormatError(f"{where}: should hold a JSON object, got {type(meta).__name__}")
    return meta


def wds_decoder(key: str, data: bytes):
    """A webdataset decode handler for Kraken's members, giving plain numpy:

        wds.WebDataset(urls).decode(kraken.format.wds_decoder)

    meta.json -> its dict; agents.ktb -> the Sample's agent arrays (float history and future,
    kraken.format.AGENT_ARRAYS); raster.ktb -> {"raster_map": uint8 (11, S, S),
    "raster_velocity": int16 (6, S, S)}; map.ktb -> its stored arrays with the points as
    "points" float64 (P, 3) metres and "signal_stop_point" float64 (n, 3) in place of the
    centimetre arrays. Other keys are left to the next handler (None).
    """
    suffix = key.lower()
    if suffix.endswith("meta.json"):
        return decode_meta(data, key)
    if not suffix.endswith(".ktb"):
        return None
    stored = decode_bundle(data, where=key)
    if suffix.endswith("agents.ktb"):
        return agents_from_stored(stored, key)
    if suffix.endswith("raster.ktb"):
        return raster_from_stored(stored, key)
    if suffix.endswith("map.ktb"):
        roadgraph, signals = map_from_stored(stored, key)
        out = {
            name: value
            for name, value in stored.items()
            if name not in ("point_step_cm", "point_jump_cm", "signal_stop_cm")
        }
        return {**out, "points": np.ascontiguousarray(roadgraph.points.values), "signal_stop_point": signals.stop_point}
    return stored


def decode_members(
    members: dict[str, bytes],
    *,
    where: str = "sample",
    buffers: RasterBuffers | None = None,
    sparse: bool = False,
    contents: tuple[str, ...] | None = None,
    map_points: bool = False,
) -> Sample:
    """Rebuilds and validates a Sample from its members (suffix -> bytes).

    Dense raster_map and raster_velocity are read-only (they may be reused buffers); copy them
    to change them.

    Args:
      members: at least the required_members of its meta; others are ignored, never decoded.
      where: names the sample (shard and key) in errors.
      buffers: where the dense rasters come from when decoding many samples in a row (a
        stream); None makes new arrays.
      sparse: give the raster as Sample.sparse_raster (its non-zero entries, never made dense)
        instead of raster_map / raster_velocity.
      contents: decode only these of meta.contents ("rasters", "vectors"); None: all. The
        members of the others are not decoded, and the sample's meta.contents names only what
        it then holds.
      map_points: give the vector map as Sample.map_points (its points, counts, kinds and
        types; only those arrays of map.ktb are decoded) instead of roadgraph and signals.

    Raises:
      FormatError: a member is missing or breaks the contract, or the sample holds none of
        `contents`.
    """
    if "meta.json" not in members:
        raise FormatError(f"{where}: missing member meta.json")
    meta = decode_meta(members["meta.json"], f"{where}.meta.json")
    version = meta.get("contract_version")
    if version != CONTRACT_VERSION:
        # Checked before anything else is decoded: another version may differ anywhere.
        raise FormatError(
            f"{where}: contract version {version!r} is not supported (this reader knows version "
            f"{CONTRACT_VERSION}); upgrade kraken or re-run the pipeline"
        )
    missing = [s for s in required_members(meta) if s not in members]
    if missing:
        raise FormatError(f"{where}: missing member(s) {', '.join(missing)}")
    return sample_from_bundles(
        meta,
        members.get("raster.ktb"),
        members["agents.ktb"],
        members.get("map.ktb"),
        where=where,
        buffers=buffers,
        sparse=sparse,
        contents=contents,
        map_points=map_points,
    )


def sample_from_bundles(
    meta: dict,
    raster_ktb: bytes | None,
    agents_ktb: bytes,
    map_ktb: bytes | None = None,
    *,
    where: str,
    buffers: RasterBuffers | None = None,
    sparse: bool = False,
    contents: tuple[str, ...] | None = None,
    map_points: bool = False,
) -> Sample:
    """A validated Sample from its meta and its bundles (decode_members' second half). A
    bundle is None when meta.contents leaves it out, and is not decoded when `contents` does
    (as decode_members)."""
    if contents is not None:
        held: list = meta["contents"] if isinstance(meta.get("contents"), list) else []
        kept = [c for c in held if c in contents]
        if not kept:
            raise FormatError(f"{where}: holds {held}, none of the {list(contents)} asked for")
        meta = {**meta, "contents": kept}
        raster_ktb = raster_ktb if "rasters" in kept else None
        map_ktb = map_ktb if "vectors" in kept else None
    agents = agents_from_stored(decode_bundle(agents_ktb, where=f"{where}.agents.ktb"), f"{where}.agents.ktb")
    rasters: dict = {"raster_map": None, "raster_velocity": None}
    if raster_ktb is not None:
        stored = decode_bundle(raster_ktb, where=f"{where}.raster.ktb")
        if sparse:
            rasters["sparse_raster"] = sparse_from_stored(stored, f"{where}.raster.ktb")
        else:
            rasters = raster_from_stored(stored, f"{where}.raster.ktb", buffers)
    vectors: dict = {}
    if map_ktb is not None and map_points:
        stored = decode_bundle(map_ktb, where=f"{where}.map.ktb", names=MAP_POINT_ARRAYS)
        vectors = {"map_points": map_points_from_stored(stored, f"{where}.map.ktb")}
    elif map_ktb is not None:
        roadgraph, signals = map_from_stored(decode_bundle(map_ktb, where=f"{where}.map.ktb"), f"{where}.map.ktb")
        vectors = {"roadgraph": roadgraph, "signals": signals}
    agent_fields: dict[str, Any] = {name: agents.get(name) for name in AGENT_ARRAYS}
    sample = Sample(
        scenario_id=str(meta.get("scenario_id")),
        meta=meta,
        **rasters,
        **agent_fields,
        **vectors,
    )
    sample.validate(where, map_checked=map_ktb is not None)
    return sample


def _references(entry: tuple) -> int:
    return sys.getrefcount(entry[0])


# What _references counts for an array that only its pool entry holds (measured, not assumed:
# what the interpreter counts for a call's argument differs between Python versions).
_UNSHARED = _references((np.empty(0), None))


class RasterBuffers:
    """Flat dense raster arrays (uint8 map, int16 velocity), reused from one decoded sample for
    a later one.

    A dense raster is 3.7 MB of which ~3 % is not zero; zeroing new arrays for every sample, and
    the page faults of fresh memory, cost ~15 % of a stream's time. A buffer is reused once
    nothing outside this pool refers to it (every view, tensor or memoryview of a numpy array
    holds a reference to it, so CPython's reference count tells), and then only the entries its
    last sample set are cleared: the arrays handed out are read-only for that reason.

    The oldest buffer of a kind is the one checked (items are usually released in the order
    they came); at most `size` of each kind are kept. Not thread-safe: one per stream.
    """

    def __init__(self, size: int = 64):
        self.size = size
        self._buffers: dict = {}  # (length, dtype) -> deque of (array, indices it set), oldest first

    def zeros(self, length: int, index: np.ndarray, dtype=np.int16) -> np.ndarray:
        """A writable zero array of `length` whose entries at `index` the caller then sets."""
        pool = self._buffers.setdefault((length, np.dtype(dtype)), collections.deque())
        if pool and _references(pool[0]) == _UNSHARED:
            array, set_before = pool.popleft()
            array.flags.writeable = True
            array[set_before] = 0
        else:
            array = np.zeros(length, dtype)
            if len(pool) >= self.size:
                pool.popleft()  # still in use: its owner frees it
        pool.append((array, index))
        return array


STORED_RASTER_ARRAYS = ("raster_size", "map_step", "map_value", "velocity_step", "velocity_value")
_STORED_RASTER_SET = frozenset(STORED_RASTER_ARRAYS)
# Not map_step: unshuffling its ~40k steps cost 11 % of a sparse decode and saved 13 % of the
# member's bytes (9.6 against 11.0 KB), the trade contract v2 made for the future increments.
_RASTER_SHUFFLED = ("velocity_step", "velocity_value")


def _steps(index: np.ndarray) -> np.ndarray:
    # Steps between increasing indices are small and compress; the indices themselves do not.
    return np.diff(index, prepend=0).astype(np.int32)


def stored_raster(sample: Sample) -> dict:
    """The raster arrays as raster.ktb stores them (non-zero entries, see the module docstring)."""
    sparse = sample.sparse().sparse_raster
    assert sparse is not None  # validated: it has rasters
    return {
        "raster_size": np.array([sparse.size], np.int32),
        "map_step": _steps(sparse.map_index),
        "map_value": sparse.map_value,
        "velocity_step": _steps(sparse.velocity_index),
        "velocity_value": sparse.velocity_value,
    }


def sparse_from_stored(stored: dict, where: str) -> SparseRaster:
    """The SparseRaster of the stored arrays (indices rebuilt from the steps).

    Raises:
      FormatError: arrays missing or unexpected, or entries that do not fit the raster.
    """
    if stored.keys() != _STORED_RASTER_SET:
        raise FormatError(f"{where}: holds {sorted(stored)}, expected {sorted(STORED_RASTER_ARRAYS)}")
    size = stored["raster_size"]
    if size.dtype != np.int32 or size.shape != (1,) or size[0] <= 0:
        raise FormatError(f"{where}: raster_size should be int32 (1,) > 0, got {size.dtype} {size.shape} {size[:1]}")
    s = int(size[0])
    out = {}
    for name, dtype, channels in (("map", np.uint8, NUM_MAP_CHANNELS), ("velocity", np.int16, NUM_VELOCITY_CHANNELS)):
        step, value = stored[f"{name}_step"], stored[f"{name}_value"]
        if step.dtype != np.int32 or value.dtype != dtype or step.shape != value.shape or step.ndim != 1:
            raise FormatError(
                f"{where}: {name}_step / {name}_value should be int32 / {np.dtype(dtype)} (n,), got "
                f"{step.dtype} {step.shape} / {value.dtype} {value.shape}"
            )
        limit = channels * s * s
        # Positive steps summing below the limit: the int32 running sum cannot overflow.
        if len(step) and (
            step[0] < 0 or (len(step) > 1 and step[1:].min() <= 0) or int(step.sum(dtype=np.int64)) >= limit
        ):
            raise FormatError(f"{where}: {name}_step should give increasing indices within [0, {limit})")
        out[f"{name}_index"], out[f"{name}_value"] = np.cumsum(step, dtype=np.int32), value
    return SparseRaster(s, **out)


def raster_from_stored(stored: dict, where: str, buffers: RasterBuffers | None = None) -> dict:
    """raster_map and raster_velocity, dense and read-only, from the stored arrays.

    Raises:
      FormatError: arrays missing or unexpected, or entries that do not fit the raster.
    """
    return dense_from_sparse(sparse_from_stored(stored, where), buffers)


def dense_from_sparse(sparse: SparseRaster, buffers: RasterBuffers | None = None) -> dict:
    """raster_map and raster_velocity, dense and read-only, from a SparseRaster (in `buffers`
    when given)."""
    s = sparse.size
    out = {}
    for name, index, value, channels in (
        ("raster_map", sparse.map_index, sparse.map_value, NUM_MAP_CHANNELS),
        ("raster_velocity", sparse.velocity_index, sparse.velocity_value, NUM_VELOCITY_CHANNELS),
    ):
        size = channels * s * s
        # A new array is calloc'd: only the pages holding entries are touched.
        flat = np.zeros(size, value.dtype) if buffers is None else buffers.zeros(size, index, value.dtype)
        flat[index] = value
        flat.flags.writeable = False
        out[name] = flat.reshape(channels, s, s)
    return out


def stored_agents(sample: Sample) -> dict:
    """The agent arrays as shards store them (STORED_AGENT_ARRAYS, fixed point)."""
    arrays = sample.agent_arrays()
    arrays["history_q"] = quantize_history(arrays.pop("history"), sample.history_valid)
    if sample.future_valid is not None:
        future = arrays.pop("future")
        arrays["future_dxy"], arrays["future_heading"] = quantize_future(future, sample.future_valid, sample.current)
    return {name: arrays[name] for name in STORED_AGENT_ARRAYS if name in arrays}


def agents_from_stored(stored: dict, where: str) -> dict:
    """The Sample's agent arrays from the stored ones (the inverse of stored_agents).

    Raises:
      FormatError: an array is missing, unexpected, or of the wrong dtype or shape.
    """
    agents = dict(stored)
    has_future = "future_valid" in agents
    expected = [n for n in STORED_AGENT_ARRAYS if has_future or not n.startswith("future")]
    unknown = sorted(set(agents) - set(expected))
    absent = [n for n in expected if n not in agents]
    if unknown or absent:
        raise FormatError(f"{where}: lacks {absent} / has unexpected {unknown}")
    allowed = {"history_q": ("<i2",), "future_dxy": ("<i2", "<i4"), "future_heading": ("<i2",)}
    for name, dtypes in allowed.items():
        if name in agents and agents[name].dtype.str not in dtypes:
            raise FormatError(f"{where}: {name} should be {' or '.join(dtypes)}, got {agents[name].dtype}")
    a = len(agents["id"])
    valid = agents["history_valid"]
    if valid.ndim != 2 or agents["history_q"].shape != (a, valid.shape[1], 5):
        raise FormatError(
            f"{where}: history_q should be ({a}, H, 5) to match history_valid {valid.shape}, "
            f"got {agents['history_q'].shape}"
        )
    agents["history"] = dequantize_history(agents.pop("history_q"))
    if has_future:
        f = agents["future_valid"].shape
        if agents["future_dxy"].shape != (*f, 2) or agents["future_heading"].shape != f or len(f) != 2:
            raise FormatError(
                f"{where}: future_dxy {agents['future_dxy'].shape} / future_heading "
                f"{agents['future_heading'].shape} do not match future_valid {f}"
            )
        if agents["current"].shape != (a, 8):
            raise FormatError(f"{where}: current should be ({a}, 8), got {agents['current'].shape}")
        agents["future"] = dequantize_future(
            agents.pop("future_dxy"), agents.pop("future_heading"), agents["future_valid"], agents["current"]
        )
    return agents
