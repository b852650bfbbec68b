"""A Sample as WebDataset members, and back.

A sample is three tar members named `<key>.<suffix>` with key = scenario id:
    <key>.meta.json    UTF-8 JSON object, keys sorted (Sample.meta)
    <key>.raster.ktb   KTB1 bundle (kraken.format.bundle): raster_map (dense), and the
                       velocity channels as their non-zero entries only: velocity_step
                       (int32, the steps between increasing flat indices into the (6, S, S)
                       array, the first from 0) and velocity_value (int16), both shuffled; they are non-zero inside agent boxes alone
                       (~0.1 % of the pixels), and writing 1.9 MB of zeros was a third of the
                       decode time
    <key>.agents.ktb   KTB1 bundle: the agent arrays, with history and future in fixed point
                       (kraken.format.quantize: history_q, future_dxy, future_heading; the
                       future arrays only when the split has a future)
`current` and `history_q` are byte-shuffled inside the bundle; everything is zstd level 3.
"""

from __future__ import annotations

import collections
import json
import sys

import numpy as np

from kraken.errors import FormatError
from kraken.format.bundle import decode_bundle, encode_bundle
from kraken.format.quantize import dequantize_future, dequantize_history, quantize_future, quantize_history
from kraken.format.sample import AGENT_ARRAYS, CONTRACT_VERSION, NUM_VELOCITY_CHANNELS, Sample

__all__ = ["MEMBER_SUFFIXES", "encode_members", "decode_members", "decode_meta", "check_key", "stored_agents",
           "agents_from_stored", "stored_raster", "raster_from_stored", "STORED_AGENT_ARRAYS", "STORED_RASTER_ARRAYS",
           "VelocityBuffers"]

MEMBER_SUFFIXES = ("meta.json", "raster.ktb", "agents.ktb")
# Shuffling helps zstd on these two; the future increments compress as well unshuffled, and
# unshuffling them cost more decode time than the bytes it saved.
_SHUFFLED = ("current", "history_q")
# What agents.ktb stores in place of the Sample's float history and future.
STORED_AGENT_ARRAYS = ("track_index", "id", "type", "is_sdc", "is_predict", "is_interest", "difficulty",
                       "current", "history_q", "history_valid", "future_dxy", "future_heading", "future_valid")


def check_key(key: str) -> str:
    """WebDataset splits member names at the first dot of the base name: keys must not hold one."""
    if not key or "." in key or "/" in key:
        raise FormatError(f"sample key should be non-empty without '.' or '/', got {key!r}")
    return key


def encode_members(sample: Sample, *, level: int = 3) -> dict[str, bytes]:
    """The sample's members, suffix -> bytes (see the module docstring)."""
    sample.validate()
    check_key(sample.scenario_id)
    meta = json.dumps(sample.meta, sort_keys=True, separators=(",", ":")).encode()
    raster = encode_bundle(stored_raster(sample), shuffle=("velocity_step", "velocity_value"), level=level)
    agents = encode_bundle(stored_agents(sample), shuffle=_SHUFFLED, level=level)
    return {"meta.json": meta, "raster.ktb": raster, "agents.ktb": agents}


def decode_meta(data: bytes, where: str = "meta.json") -> dict:
    try:
        meta = json.loads(data)
    except (ValueError, UnicodeDecodeError) as err:
        raise FormatError(f"{where}: not JSON ({err})") from None
    if not isinstance(meta, dict):
        raise FormatError(f"{where}: should hold a JSON object, got {type(meta).__name__}")
    return meta


def decode_members(members: dict[str, bytes], *, where: str = "sample",
                   buffers: VelocityBuffers | None = None) -> Sample:
    """Rebuilds and validates a Sample from its members (suffix -> bytes).

    raster_map and raster_velocity are read-only (the first is a view of the decompressed
    bundle, the second may be a reused buffer); copy them to change them.

    Args:
      members: at least the MEMBER_SUFFIXES; other members are ignored, never decoded.
      where: names the sample (shard and key) in errors.
      buffers: where raster_velocity comes from when decoding many samples in a row (a stream);
        None makes a new array.

    Raises:
      FormatError: a member is missing or breaks the contract.
    """
    missing = [s for s in MEMBER_SUFFIXES if s not in members]
    if missing:
        raise FormatError(f"{where}: missing member(s) {', '.join(missing)}")
    meta = decode_meta(members["meta.json"], f"{where}.meta.json")
    version = meta.get("contract_version")
    if version != CONTRACT_VERSION:
        # Checked before anything else is decoded: another version may differ anywhere.
        raise FormatError(
            f"{where}: contract version {version!r} is not supported (this reader knows version "
            f"{CONTRACT_VERSION}); upgrade kraken or re-run the pipeline"
        )
    agents = agents_from_stored(decode_bundle(members["agents.ktb"], where=f"{where}.agents.ktb"), f"{where}.agents.ktb")
    rasters = raster_from_stored(decode_bundle(members["raster.ktb"], where=f"{where}.raster.ktb"),
                                 f"{where}.raster.ktb", buffers)
    sample = Sample(
        scenario_id=str(meta.get("scenario_id")),
        meta=meta,
        **rasters,
        **{name: agents.get(name) for name in AGENT_ARRAYS},
    )
    sample.validate(where)
    return sample


def _references(entry: tuple) -> int:
    return sys.getrefcount(entry[0])


# What _references counts for an array that only its pool entry holds (measured, not assumed:
# what the interpreter counts for a call's argument differs between Python versions).
_UNSHARED = _references((np.empty(0), None))


class VelocityBuffers:
    """Flat int16 velocity arrays, reused from one decoded sample for a later one.

    A velocity raster is 1.9 MB of which ~0.1 % is not zero; zeroing a new array for every
    sample, and the page faults of fresh memory, cost ~15 % of a stream's time. A buffer is
    reused once nothing outside this pool refers to it (every view, tensor or memoryview of a
    numpy array holds a reference to it, so CPython's reference count tells), and then only the
    entries its last sample set are cleared: the arrays handed out are read-only for that reason.

    The oldest buffer is the one checked (items are usually released in the order they came);
    at most `size` are kept. Not thread-safe: one per stream.
    """

    def __init__(self, size: int = 64):
        self.size = size
        self._buffers: collections.deque = collections.deque()  # (array, indices it set), oldest first

    def zeros(self, length: int, index: np.ndarray) -> np.ndarray:
        """A writable zero array of `length` whose entries at `index` the caller then sets."""
        if self._buffers and len(self._buffers[0][0]) == length and _references(self._buffers[0]) == _UNSHARED:
            array, set_before = self._buffers.popleft()
            array.flags.writeable = True
            array[set_before] = 0
        else:
            array = np.zeros(length, np.int16)
            if len(self._buffers) >= self.size:
                self._buffers.popleft()  # still in use: its owner frees it
        self._buffers.append((array, index))
        return array


STORED_RASTER_ARRAYS = ("raster_map", "velocity_step", "velocity_value")
_STORED_RASTER_SET = frozenset(STORED_RASTER_ARRAYS)


def flat_nonzero(flat: np.ndarray) -> np.ndarray:
    """np.flatnonzero of a 1-D int16 array, in increasing order.

    Tests four values at a time as 64-bit words first: a velocity raster is ~0.1 % non-zero,
    and numpy 1.23's flatnonzero over its 960,000 int16 values took 1.5 ms, this 0.46 ms.
    """
    if flat.dtype != np.int16 or flat.size % 4 or not flat.flags.c_contiguous:
        return np.flatnonzero(flat)
    words = np.flatnonzero(flat.view(np.uint64))
    candidates = (words[:, None] * 4 + np.arange(4)).reshape(-1)
    return candidates[flat[candidates] != 0]


def stored_raster(sample: Sample) -> dict:
    """The raster arrays as raster.ktb stores them (dense map, sparse velocity)."""
    flat = sample.raster_velocity.reshape(-1)
    index = flat_nonzero(flat)
    # Steps between increasing indices are small and compress; the indices themselves do not.
    step = np.diff(index, prepend=0).astype(np.int32)
    return {"raster_map": sample.raster_map, "velocity_step": step, "velocity_value": flat[index]}


def raster_from_stored(stored: dict, where: str, buffers: VelocityBuffers | None = None) -> dict:
    """raster_map and the dense raster_velocity (read-only) from the stored arrays.

    Raises:
      FormatError: arrays missing or unexpected, or velocity entries that do not fit the raster.
    """
    if stored.keys() != _STORED_RASTER_SET:
        raise FormatError(f"{where}: holds {sorted(stored)}, expected {sorted(STORED_RASTER_ARRAYS)}")
    raster_map, step, value = stored["raster_map"], stored["velocity_step"], stored["velocity_value"]
    if raster_map.ndim != 3:
        raise FormatError(f"{where}: raster_map should be (11, S, S), got {raster_map.shape}")
    shape = (NUM_VELOCITY_CHANNELS, *raster_map.shape[1:])
    if step.dtype != np.int32 or value.dtype != np.int16 or step.shape != value.shape or step.ndim != 1:
        raise FormatError(f"{where}: velocity_step / velocity_value should be int32 / int16 (n,), got "
                          f"{step.dtype} {step.shape} / {value.dtype} {value.shape}")
    size = shape[0] * shape[1] * shape[2]
    index = np.cumsum(step, dtype=np.int64)
    if len(step) and (step[0] < 0 or (len(step) > 1 and step[1:].min() <= 0) or index[-1] >= size):
        raise FormatError(f"{where}: velocity_step should give increasing indices within [0, {size})")
    # A new array is calloc'd: only the pages holding agents are touched.
    velocity = np.zeros(size, np.int16) if buffers is None else buffers.zeros(size, index)
    velocity[index] = value
    velocity.flags.writeable = False
    return {"raster_map": raster_map, "raster_velocity": velocity.reshape(shape)}


def stored_agents(sample: Sample) -> dict:
    """The agent arrays as shards store them (STORED_AGENT_ARRAYS, fixed point)."""
    arrays = sample.agent_arrays()
    arrays["history_q"] = quantize_history(arrays.pop("history"), sample.history_valid)
    if sample.has_future:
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
        raise FormatError(f"{where}: history_q should be ({a}, H, 5) to match history_valid {valid.shape}, "
                          f"got {agents['history_q'].shape}")
    agents["history"] = dequantize_history(agents.pop("history_q"))
    if has_future:
        f = agents["future_valid"].shape
        if agents["future_dxy"].shape != (*f, 2) or agents["future_heading"].shape != f or len(f) != 2:
            raise FormatError(f"{where}: future_dxy {agents['future_dxy'].shape} / future_heading "
                              f"{agents['future_heading'].shape} do not match future_valid {f}")
        if agents["current"].shape != (a, 8):
            raise FormatError(f"{where}: current should be ({a}, 8), got {agents['current'].shape}")
        agents["future"] = dequantize_future(
            agents.pop("future_dxy"), agents.pop("future_heading"), agents["future_valid"], agents["current"]
        )
    return agents
