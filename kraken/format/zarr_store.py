"""One shard of samples as a Zarr store of named, typed arrays (zarr v2 on-disk format).

Any zarr reader (zarr-python 2.18 or 3, xarray.open_zarr, dask.array.from_zarr) gets every
value of a Sample from it without Kraken: floats are floats (the fixed point of the tar's
bundles is carried by numcodecs' FixedScaleOffset and Delta filters, which decode to the same
bits kraken.format.quantize does), arrays are named and carry their dimension names
(`_ARRAY_DIMENSIONS`), units and frames in their attributes. docs/FORMAT.md ("Zarr") lists
every array; in short, for N samples:

    per sample (one chunk, read when the store is opened): scenario_id, num_agents, and the
      entry counts of the variable-length arrays (raster_map_count, raster_velocity_count,
      map_feature_count)
    per sample and agent, padded to the shard's largest scene (slots past num_agents are 0):
      track_index, id, type, is_sdc, is_predict, is_interest, difficulty, current (agent,
      current_field), history (agent, history_field, history_step), history_valid, future
      (agent, future_field, future_step), future_valid
    rasters (meta.contents "rasters"), sparse: raster_map_index / raster_map_value and
      raster_velocity_index / raster_velocity_value, the flat C-order indices into the (11, S, S)
      / (6, S, S) rasters and the values there, padded
    vector map ("vectors"): map_id, map_kind, map_type, map_point_count, map_speed_limit_mph,
      map_interpolating (per feature), map_points (xyz, point), each link list (map_entry_lanes
      ...) with its per-feature counts, signal_count (per history step), signal_lane,
      signal_state, signal_stop_point

Every per-sample array is chunked one sample to a chunk, so random access reads one chunk file
of each array it needs. ZarrShard reads those files itself when an array has that layout
(os.pread, or one GET through fsspec for a URL) and decodes them with the codecs the array
names; an array that another tool re-chunked goes through zarr. Trajectories and points are
stored field-major (x of every step, then y, ...), so that Delta runs along time: a Sample's
history is `history[i, :a].transpose(0, 2, 1)`.

Writes go to `<path>.partial` and are renamed into place, so a store that exists is complete.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import shutil
from typing import Any

import numpy as np

from kraken.errors import FormatError
from kraken.format.members import RasterBuffers, decode_members, dense_from_sparse
from kraken.format.quantize import ANGLE_SCALE
from kraken.format.sample import (
    AGENT_ARRAYS,
    CONTRACT_VERSION,
    CURRENT_FIELDS,
    FUTURE_FIELDS,
    HISTORY_FIELDS,
    Sample,
    SparseRaster,
)
from kraken.format.vector_map import POINT_SCALE, MapPoints, point_increments
from kraken.paths import is_remote
from kraken.scene.types import ROADGRAPH_LINKS, Ragged, RoadGraph, TrafficSignals

__all__ = ["write_zarr_shard", "ZarrShard", "ARRAYS"]


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    """One array of a store: its dims (the first is always "sample"), dtype, filters and
    attributes. `part` says which stores have it: "index" and "agents" (all), "future" (splits
    with a future), "rasters" or "vectors" (meta.contents). Arrays of dims ("sample",) are one
    chunk, read when a store is opened; every other array one chunk a sample."""

    name: str
    dims: tuple[str, ...]
    dtype: str
    part: str
    filters: tuple = ()
    attrs: tuple = ()  # (key, value) pairs


def _fixed(scale: int, dtype: str, stored: str, shuffle: bool = True) -> tuple:
    """Floats on a grid of 1/scale as integers, differenced along the last axis (and
    byte-shuffled, which helps zstd where the differences are not mostly small)."""
    return (
        {"id": "fixedscaleoffset", "offset": 0, "scale": scale, "dtype": dtype, "astype": stored},
        {"id": "delta", "dtype": stored, "astype": stored},
        *(({"id": "shuffle", "elementsize": np.dtype(stored).itemsize},) if shuffle else ()),
    )


_SCENE = (("frame", "scene: global axes, origin meta.origin (metres)"),)
ARRAYS = (
    ArraySpec("scenario_id", ("sample",), "<U64", "index"),
    ArraySpec("num_agents", ("sample",), "<i4", "index", attrs=(("description", "agent slots in use"),)),
    ArraySpec("raster_map_count", ("sample",), "<i4", "rasters"),
    ArraySpec("raster_velocity_count", ("sample",), "<i4", "rasters"),
    ArraySpec("map_feature_count", ("sample",), "<i4", "vectors"),
    ArraySpec("track_index", ("sample", "agent"), "<i4", "agents"),
    ArraySpec("id", ("sample", "agent"), "<i4", "agents"),
    ArraySpec("type", ("sample", "agent"), "|i1", "agents", attrs=(("description", "ObjectType"),)),
    ArraySpec("is_sdc", ("sample", "agent"), "|b1", "agents"),
    ArraySpec("is_predict", ("sample", "agent"), "|b1", "agents", attrs=(("description", "tracks_to_predict"),)),
    ArraySpec("is_interest", ("sample", "agent"), "|b1", "agents", attrs=(("description", "objects_of_interest"),)),
    ArraySpec("difficulty", ("sample", "agent"), "|i1", "agents"),
    ArraySpec(
        "current",
        ("sample", "agent", "current_field"),
        "<f4",
        "agents",
        ({"id": "shuffle", "elementsize": 4},),
        (*_SCENE, ("fields", list(CURRENT_FIELDS)), ("units", "m, m, rad, m/s, m/s, m, m, m")),
    ),
    ArraySpec(
        "history",
        ("sample", "agent", "history_field", "history_step"),
        "<f4",
        "agents",
        _fixed(ANGLE_SCALE, "<f4", "<i4"),
        (
            ("frame", "agent: origin at its current position, +x along its heading"),
            ("fields", list(HISTORY_FIELDS)),
            ("units", "m, m, rad, m/s, m/s"),
            ("description", "oldest step first, the current step last; 0 where not valid"),
        ),
    ),
    ArraySpec("history_valid", ("sample", "agent", "history_step"), "|b1", "agents"),
    ArraySpec(
        "future",
        ("sample", "agent", "future_field", "future_step"),
        "<f4",
        "future",
        _fixed(ANGLE_SCALE, "<f4", "<i8", shuffle=False),
        (*_SCENE, ("fields", list(FUTURE_FIELDS)), ("units", "m, m, rad"), ("description", "0 where not valid")),
    ),
    ArraySpec("future_valid", ("sample", "agent", "future_step"), "|b1", "future"),
    ArraySpec(
        "raster_map_index",
        ("sample", "raster_map_entry"),
        "<i4",
        "rasters",
        ({"id": "delta", "dtype": "<i4", "astype": "<i4"},),
        (
            (
                "description",
                "flat C-order index into the (11, S, S) raster_map, increasing; the first "
                "raster_map_count[i] entries are real",
            ),
        ),
    ),
    ArraySpec("raster_map_value", ("sample", "raster_map_entry"), "|u1", "rasters"),
    ArraySpec(
        "raster_velocity_index",
        ("sample", "raster_velocity_entry"),
        "<i4",
        "rasters",
        ({"id": "delta", "dtype": "<i4", "astype": "<i4"},),
        (("description", "flat C-order index into the (6, S, S) raster_velocity, increasing"),),
    ),
    ArraySpec(
        "raster_velocity_value",
        ("sample", "raster_velocity_entry"),
        "<i2",
        "rasters",
        ({"id": "shuffle", "elementsize": 2},),
        (("units", "0.01 m/s"),),
    ),
    ArraySpec("map_id", ("sample", "map_feature"), "<i8", "vectors"),
    ArraySpec("map_kind", ("sample", "map_feature"), "|i1", "vectors", attrs=(("description", "MapFeatureKind"),)),
    ArraySpec("map_type", ("sample", "map_feature"), "|i1", "vectors"),
    ArraySpec("map_point_count", ("sample", "map_feature"), "<i4", "vectors"),
    ArraySpec("map_speed_limit_mph", ("sample", "map_feature"), "<f8", "vectors"),
    ArraySpec("map_interpolating", ("sample", "map_feature"), "|b1", "vectors"),
    ArraySpec(
        "map_points",
        ("sample", "xyz", "map_point"),
        "<f8",
        "vectors",
        _fixed(POINT_SCALE, "<f8", "<i4"),
        (
            *_SCENE,
            ("units", "m, to 1 cm"),
            ("description", "every feature's points back to back (map_point_count each), x row, y row, z row"),
        ),
    ),
    *(
        spec
        for name, item in ROADGRAPH_LINKS.items()
        for spec in (
            ArraySpec(
                f"map_{name}", ("sample", f"map_{name}_entry", *(f"map_{name}_column",) * len(item)), "<i8", "vectors"
            ),
            ArraySpec(f"map_{name}_count", ("sample", "map_feature"), "<i4", "vectors"),
        )
    ),
    ArraySpec(
        "signal_count",
        ("sample", "history_step"),
        "<i4",
        "vectors",
        attrs=(("description", "signal entries of each history step"),),
    ),
    ArraySpec("signal_lane", ("sample", "signal_entry"), "<i8", "vectors"),
    ArraySpec("signal_state", ("sample", "signal_entry"), "|i1", "vectors"),
    ArraySpec(
        "signal_stop_point",
        ("sample", "signal_entry", "xyz"),
        "<f8",
        "vectors",
        _fixed(POINT_SCALE, "<f8", "<i8"),
        _SCENE,
    ),
)
_SPEC = {spec.name: spec for spec in ARRAYS}
# The agent arrays stored as the Sample holds them (history and future are transposed).
_AGENT_ROWS = tuple(name for name in AGENT_ARRAYS if name not in ("history", "future", "future_valid"))


def _rows(sample: Sample) -> dict[str, np.ndarray]:
    """The sample's row of every per-sample array it has (unpadded; "index" arrays as scalars)."""
    rows: dict = {"scenario_id": np.array(sample.scenario_id), "num_agents": np.array(sample.num_agents, np.int32)}
    for name in _AGENT_ROWS:
        rows[name] = getattr(sample, name)
    rows["history"] = sample.history.transpose(0, 2, 1)
    if sample.future is not None:
        rows["future"], rows["future_valid"] = sample.future.transpose(0, 2, 1), sample.future_valid
    if sample.has_rasters:
        sparse = sample.sparse().sparse_raster
        assert sparse is not None  # validated: it has rasters
        rows.update(
            raster_map_count=np.array(len(sparse.map_index), np.int32),
            raster_velocity_count=np.array(len(sparse.velocity_index), np.int32),
            raster_map_index=sparse.map_index,
            raster_map_value=sparse.map_value,
            raster_velocity_index=sparse.velocity_index,
            raster_velocity_value=sparse.velocity_value,
        )
    if sample.has_vectors:
        rg, signals = sample.roadgraph, sample.signals
        assert rg is not None and signals is not None  # validated: it has vectors
        rows.update(
            map_feature_count=np.array(rg.num_features, np.int32),
            map_id=rg.id,
            map_kind=rg.kind,
            map_type=rg.type,
            map_point_count=rg.points.lengths.astype(np.int32),
            map_speed_limit_mph=rg.speed_limit_mph,
            map_interpolating=rg.interpolating,
            map_points=rg.points.values.T,
            signal_count=signals.lane.lengths.astype(np.int32),
            signal_lane=signals.lane.values,
            signal_state=signals.state,
            signal_stop_point=signals.stop_point,
        )
        for name in ROADGRAPH_LINKS:
            ragged = getattr(rg, name)
            rows[f"map_{name}"], rows[f"map_{name}_count"] = ragged.values, ragged.lengths.astype(np.int32)
    return rows


def _padded_shape(rows: list[np.ndarray]) -> tuple[int, ...]:
    """Each dim the largest of the rows' (at least 1: a chunk is never empty)."""
    shape = np.max([r.shape for r in rows], axis=0)
    return tuple(max(1, int(n)) for n in shape)


_COMPRESSOR = {"id": "zstd", "level": 3, "checksum": False}


def _encoder(config: dict):
    """A function array -> array-or-bytes that does one of the writer's codecs as numcodecs
    does it (the same values decode; numcodecs' per-call conversions cost more than the work on
    a sample's row, and it builds a zstd context a call)."""
    codec_id = config["id"]
    if codec_id == "zstd":
        from kraken.format.bundle import zstd_compressor

        return zstd_compressor(config["level"]).compress
    if codec_id == "delta":
        dtype, stored = np.dtype(config["dtype"]), np.dtype(config.get("astype") or config["dtype"])

        def delta(data):  # numcodecs: enc[0] = arr[0]; enc[1:] = np.diff(arr)
            flat = np.asarray(data).reshape(-1).view(dtype)
            enc = np.empty(flat.shape, stored)
            enc[:1] = flat[:1]
            enc[1:] = np.subtract(flat[1:], flat[:-1])
            return enc

        return delta
    if codec_id == "fixedscaleoffset":
        dtype, stored, scale, offset = (
            np.dtype(config["dtype"]),
            np.dtype(config["astype"]),
            config["scale"],
            config["offset"],
        )
        limits = np.iinfo(stored)

        def fixed(data):  # numcodecs: np.around((arr - offset) * scale).astype(astype)
            units = np.around((np.asarray(data).reshape(-1).view(dtype) - offset) * scale)
            # The featurizer's coordinate bound keeps every value in range; numcodecs would wrap.
            if units.size and not (limits.min <= units.min() and units.max() <= limits.max):
                raise FormatError(f"a value beyond {stored} after FixedScaleOffset({scale})")
            return units.astype(stored)

        return fixed
    if codec_id == "shuffle":
        size = config["elementsize"]

        def shuffle(data):  # byte planes: every element's first byte, then every second byte, ...
            return np.ascontiguousarray(np.asarray(data).reshape(-1).view(np.uint8).reshape(-1, size).T)

        return shuffle
    raise ValueError(f"the Zarr writer has no encoder for codec {codec_id!r}")


def _encode_chunk(chunk: np.ndarray, encoders) -> bytes:
    """The chunk through the filters' encoders and the compressor's, the last of `encoders`."""
    data = np.ascontiguousarray(chunk)
    for encode in encoders[:-1]:
        data = encode(data)
    return encoders[-1](data)


class _StoreFiles:
    """Writes a store's files under `root`, keeping what the shard summary lists of each: its
    path from the store's parent ("NAME.zarr/history/0.0.0.0"), bytes and sha256, so nothing is
    read back to list them."""

    def __init__(self, root: str, name: str):
        self.root, self.name = root, name
        self.files: list[dict] = []

    def write(self, rel: str, data: bytes) -> None:
        fd = os.open(os.path.join(self.root, rel), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
        finally:
            os.close(fd)
        self.files.append(
            {"path": f"{self.name}/{rel}", "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        )

    def write_json(self, rel: str, value: dict) -> None:
        self.write(rel, json.dumps(value, sort_keys=True, separators=(",", ":")).encode())


def write_zarr_shard(path: str, samples, attrs: dict | None = None) -> list[dict]:
    """Writes samples, in order, as one store at `path` (a local directory).

    The store's files are those of the zarr v2 specification (.zgroup, .zattrs, .zarray,
    .zmetadata, chunk files named i.0.0 ...), written here directly: zarr's per-array and
    per-chunk calls cost more than the encoding.

    Args:
      samples: an iterable of Samples, or of their members (dicts suffix -> bytes, as
        kraken.format.encode_members gives them), all with the same meta.contents; consumed once.
      attrs: extra store attributes (config hash, split, ...).

    Returns:
      Every file written, sorted by path: {"path": from the store's parent, "bytes", "sha256"}
      (the shard summary's entries; kraken.format.digest).

    Raises:
      FormatError: no samples, samples of another contract version or of different contents,
        or members that break the contract.
    """
    tmp = f"{path}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    metas: list[dict] = []
    rows: list[dict[str, np.ndarray]] = []
    for item in samples:
        sample = item if isinstance(item, Sample) else decode_members(item, where=path, sparse=True)
        if sample.meta.get("contract_version") != CONTRACT_VERSION:
            raise FormatError(
                f"{path}: sample {sample.scenario_id!r} has contract version "
                f"{sample.meta.get('contract_version')!r}, this writer writes {CONTRACT_VERSION}"
            )
        if metas and sample.meta["contents"] != metas[0]["contents"]:
            raise FormatError(
                f"{path}: sample {sample.scenario_id!r} holds {sample.meta['contents']}, the store's "
                f"first sample {metas[0]['contents']}: one store, one contents"
            )
        metas.append(sample.meta)
        rows.append(_rows(sample))
    if not metas:
        raise FormatError(f"{path}: a shard needs at least one sample")
    os.makedirs(tmp)
    out = _StoreFiles(tmp, os.path.basename(path.rstrip("/")))
    metadata: dict[str, Any] = {".zgroup": {"zarr_format": 2}}
    for spec in ARRAYS:
        if spec.name not in rows[0]:
            continue
        encoders = [_encoder(f) for f in (*spec.filters, _COMPRESSOR)]
        if spec.dims == ("sample",):
            shape: tuple[int, ...] = (len(rows),)
            chunk_shape: tuple[int, ...] = shape
        else:
            row_shape = _padded_shape([r[spec.name] for r in rows])
            shape, chunk_shape = (len(rows), *row_shape), (1, *row_shape)
        metadata.update(
            _array_metadata(spec.name, spec.dims, spec.dtype, shape, chunk_shape, spec.filters, dict(spec.attrs))
        )
        os.makedirs(os.path.join(tmp, spec.name))
        for key, chunk in _chunks(spec, rows, chunk_shape):
            try:
                data = _encode_chunk(chunk, encoders)
            except FormatError as err:
                raise FormatError(f"{path}: array {spec.name}, chunk {key}: {err}") from None
            out.write(f"{spec.name}/{key}", data)
    for dim, names in (
        ("current_field", CURRENT_FIELDS),
        ("history_field", HISTORY_FIELDS),
        ("future_field", FUTURE_FIELDS),
        ("xyz", ("x", "y", "z")),
    ):
        # The names along the field dims, as coordinate arrays (xarray shows them as coordinates).
        if not any(dim in spec.dims for spec in ARRAYS if spec.name in rows[0]):
            continue
        metadata.update(_array_metadata(dim, (dim,), "<U8", (len(names),), (len(names),), (), {}))
        os.makedirs(os.path.join(tmp, dim))
        out.write(f"{dim}/0", _encode_chunk(np.array(names, "<U8"), [_encoder(_COMPRESSOR)]))
    metadata[".zattrs"] = {
        **(attrs or {}),
        "kraken_contract_version": CONTRACT_VERSION,
        "num_samples": len(metas),
        "contents": metas[0]["contents"],
        "meta": metas,
    }
    for key, value in metadata.items():
        out.write_json(key, value)
    out.write_json(".zmetadata", {"metadata": metadata, "zarr_consolidated_format": 1})
    shutil.rmtree(path, ignore_errors=True)
    os.replace(tmp, path)
    return sorted(out.files, key=lambda f: f["path"])


def _chunks(spec: ArraySpec, rows: list[dict[str, np.ndarray]], chunk_shape: tuple[int, ...]):
    """(chunk key, chunk) of one array: the "index" arrays' one chunk, or each sample's row
    padded with 0 to chunk_shape, one at a time in one buffer (zeroed again where a row filled
    it), so no chunk is allocated or kept."""
    if spec.dims == ("sample",):
        yield "0", np.array([r[spec.name] for r in rows], spec.dtype)
        return
    buffer = np.zeros(chunk_shape, spec.dtype)
    suffix = ".0" * (len(chunk_shape) - 1)
    for i, r in enumerate(rows):
        filled: tuple = (0, *(slice(0, n) for n in r[spec.name].shape))
        buffer[filled] = r[spec.name]
        yield f"{i}{suffix}", buffer
        buffer[filled] = 0


def _array_metadata(name: str, dims, dtype: str, shape, chunks, filters: tuple, attrs: dict) -> dict:
    """The .zarray and .zattrs of one array (zarr v2 specification). No fill value: every chunk
    is written, and xarray would read a fill value of 0 as "missing" (NaN)."""
    return {
        f"{name}/.zarray": {
            "zarr_format": 2,
            "shape": list(shape),
            "chunks": list(chunks),
            "dtype": dtype,
            "fill_value": None,
            "order": "C",
            "dimension_separator": ".",
            "filters": [dict(f) for f in filters] or None,
            "compressor": dict(_COMPRESSOR),
        },
        f"{name}/.zattrs": {"_ARRAY_DIMENSIONS": list(dims), **attrs},
    }


class _Rows:
    """Sample i's row of one array (the whole array for a ("sample",) one): its chunk file
    read and decoded here when the array holds one sample a chunk (the writer's layout,
    whatever the codecs), through zarr otherwise (`array`: a callable giving the zarr array)."""

    def __init__(self, root: str, name: str, spec: dict, array, fs=None):

        self.name, self.fs, self._array = name, fs, array
        self.dir = os.path.join(root, name) if fs is None else f"{root}/{name}"
        shape, chunks = list(spec["shape"]), list(spec["chunks"])
        self.dtype = np.dtype(spec["dtype"])
        self.whole = len(shape) == 1  # a ("sample",) array: one row for all samples
        self.row_shape = tuple(shape) if self.whole else tuple(shape[1:])
        self.size = int(np.prod(self.row_shape))
        self.fast = (
            spec.get("zarr_format") == 2
            and spec.get("order", "C") == "C"
            and (chunks == shape if self.whole else chunks[0] == 1 and chunks[1:] == shape[1:])
        )
        separator = spec.get("dimension_separator") or "."
        self.suffix = "" if self.whole else separator.join([""] + ["0"] * len(self.row_shape))
        self.decoders = [_decoder(f) for f in reversed(spec.get("filters") or [])]
        if spec.get("compressor"):
            self.decoders.insert(0, _decoder(spec["compressor"]))
        self.fill = spec.get("fill_value") or 0

    def __call__(self, i: int = 0) -> np.ndarray:
        if not self.fast:
            array = self._array()
            return np.asarray(array[:] if self.whole else array[i])
        key = "0" if self.whole else f"{i}{self.suffix}"
        try:
            data = self._read(key)
        except FileNotFoundError:  # zarr leaves out a chunk that is all fill value (0 when it has none)
            return np.full(self.row_shape, self.fill, self.dtype)
        for decode in self.decoders:
            data = decode(data)
        row = np.frombuffer(data, self.dtype) if isinstance(data, bytes) else data.reshape(-1).view(self.dtype)
        if row.size != self.size:
            raise FormatError(f"{self.dir}/{key}: chunk holds {row.size} values, the array's rows {self.size}")
        return row.reshape(self.row_shape)

    def _read(self, key: str) -> bytes:
        if self.fs is not None:
            return self.fs.cat_file(f"{self.dir}/{key}")
        fd = os.open(os.path.join(self.dir, key), os.O_RDONLY)
        try:
            return os.read(fd, os.fstat(fd).st_size)
        finally:
            os.close(fd)


def _decoder(config: dict):
    """A function bytes-or-array -> bytes-or-array that undoes one codec. The writer's codecs
    are decoded here exactly as numcodecs decodes them (without its per-call conversions, which
    cost more than the work on a sample's row); any other codec by numcodecs."""
    import numcodecs

    codec_id = config.get("id")
    if codec_id == "zstd":
        from kraken.format.bundle import zstd_decompress

        return zstd_decompress
    if codec_id == "delta":
        stored, dtype = np.dtype(config.get("astype") or config["dtype"]), np.dtype(config["dtype"])

        def undo_delta(data):
            enc = _view(data, stored)
            return np.cumsum(enc, out=np.empty(enc.shape, dtype))

        return undo_delta
    if codec_id == "fixedscaleoffset" and not config.get("offset"):
        stored, dtype, scale = np.dtype(config["astype"]), np.dtype(config["dtype"]), config["scale"]

        def undo_fixed(data):  # numcodecs: (enc / scale + offset).astype(dtype); offset 0 adds nothing
            return (_view(data, stored) / scale).astype(dtype)

        return undo_fixed
    return numcodecs.get_codec(config).decode


def _view(data, dtype: np.dtype) -> np.ndarray:
    return (
        np.frombuffer(data, dtype) if isinstance(data, (bytes, bytearray, memoryview)) else data.reshape(-1).view(dtype)
    )


class ZarrShard:
    """Reads samples from one store written by write_zarr_shard (or re-chunked or recompressed
    since: anything zarr reads reads the same).

    Raises:
      FormatError: the store is missing, of an unknown contract version, or incomplete.
    """

    def __init__(self, path: str):
        self.path = str(path)
        fs, root = None, self.path
        if is_remote(self.path):  # an object store, through fsspec (s3fs, gcsfs)
            import fsspec

            fs, root = fsspec.core.url_to_fs(self.path)
        self._root, self._fs = root, fs
        self._zarr_group: Any = None
        if not (os.path.isfile(os.path.join(root, ".zgroup")) if fs is None else fs.exists(f"{root}/.zgroup")):
            raise FormatError(f"{self.path}: no Zarr shard here")
        try:
            attrs, specs = self._metadata()
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise FormatError(f"{self.path}: not a readable Zarr store ({err})") from None
        version = attrs.get("kraken_contract_version")
        if version != CONTRACT_VERSION:
            raise FormatError(
                f"{self.path}: contract version {version!r} is not supported (this reader knows "
                f"version {CONTRACT_VERSION}); re-run the pipeline"
            )
        self.attrs = attrs
        meta = attrs.get("meta")
        if not isinstance(meta, list) or attrs.get("num_samples") != len(meta) or not meta:
            raise FormatError(f"{self.path}: .zattrs should hold num_samples and a list of that many metas")
        self.meta: list[dict] = meta
        self.scenario_ids = [m["scenario_id"] for m in self.meta]
        self._index = {sid: i for i, sid in enumerate(self.scenario_ids)}
        contents = self.meta[0].get("contents", [])
        parts = {"index", "agents", *contents, *(("future",) if "future_valid" in specs else ())}
        wanted = [spec for spec in ARRAYS if spec.part in parts]
        missing = [spec.name for spec in wanted if spec.name not in specs]
        if missing:
            raise FormatError(
                f"{self.path}: lacks the array(s) {', '.join(missing)} of contract v{CONTRACT_VERSION} "
                f"for contents {contents}"
            )
        n = len(self.meta)
        self._rows = {}
        for spec in wanted:
            stored = specs[spec.name]
            if list(stored.get("shape", ()))[:1] != [n] or np.dtype(stored.get("dtype", "|V1")) != np.dtype(spec.dtype):
                raise FormatError(
                    f"{self.path}: {spec.name} should be {np.dtype(spec.dtype)} with {n} rows, got "
                    f"{stored.get('dtype')} {stored.get('shape')}"
                )
            self._rows[spec.name] = _Rows(root, spec.name, stored, functools.partial(self._zarr_array, spec.name), fs)
        self._counts = {spec.name: self._rows.pop(spec.name)() for spec in wanted if spec.dims == ("sample",)}
        if list(self._counts["scenario_id"]) != self.scenario_ids:
            raise FormatError(f"{self.path}: scenario_id does not list the samples of .zattrs meta in order")
        num_agents = self._counts["num_agents"]
        width = self._rows["id"].row_shape[0]
        if (num_agents < 0).any() or (num_agents > width).any():
            raise FormatError(f"{self.path}: num_agents should lie in 0..{width} (the agent dim)")
        self._offsets = np.zeros(n + 1, np.int64)
        np.cumsum(num_agents, out=self._offsets[1:])
        self._agent_arrays: dict[str, np.ndarray] = {}

    def _read(self, name: str) -> bytes:
        if self._fs is not None:
            return self._fs.cat_file(f"{self._root}/{name}")
        with open(os.path.join(self._root, name), "rb") as f:
            return f.read()

    def _metadata(self) -> tuple[dict, dict[str, dict]]:
        """The store's attributes and each array's .zarray: the arrays' from the consolidated
        metadata when there is some (a tool that changes an array must consolidate again, as
        xarray and zarr's consolidated readers require), else from each array's file."""
        try:
            consolidated = json.loads(self._read(".zmetadata"))["metadata"]
        except FileNotFoundError:
            consolidated = None
        attrs = json.loads(self._read(".zattrs"))  # the store's own, should a tool have changed it since
        if consolidated is not None:
            specs = {key[: -len("/.zarray")]: value for key, value in consolidated.items() if key.endswith("/.zarray")}
            return attrs, specs
        specs = {}
        for spec in ARRAYS:
            try:
                specs[spec.name] = json.loads(self._read(f"{spec.name}/.zarray"))
            except FileNotFoundError:
                pass
        return attrs, specs

    def _zarr_array(self, name: str):
        """The zarr array `name`, for the arrays not laid out one sample a chunk."""
        if self._zarr_group is None:
            import zarr

            self._zarr_group = zarr.open_group(self.path, mode="r")
        return self._zarr_group[name]

    def __len__(self) -> int:
        return len(self.meta)

    @property
    def agent_offsets(self) -> np.ndarray:
        """int64 (N + 1,): sample i owns agents agent_offsets[i]:agent_offsets[i+1] of agent_array."""
        return self._offsets

    def agent_array(self, name: str) -> np.ndarray:
        """One per-agent array (type, is_predict, ...) of every sample, back to back (see
        agent_offsets); read once and kept."""
        if name not in self._agent_arrays:
            if name not in self._rows or _SPEC[name].dims[:2] != ("sample", "agent"):
                raise KeyError(f"{self.path}: no per-agent array {name!r}")
            num_agents = self._counts["num_agents"]
            self._agent_arrays[name] = np.concatenate([self._rows[name](i)[: num_agents[i]] for i in range(len(self))])
        return self._agent_arrays[name]

    @property
    def is_predict(self) -> np.ndarray:
        """bool (M,): every sample's is_predict, back to back (see agent_offsets)."""
        return self.agent_array("is_predict")

    def index_of(self, scenario_id: str) -> int:
        if scenario_id not in self._index:
            raise KeyError(f"{self.path}: no scenario {scenario_id!r}")
        return self._index[scenario_id]

    def _check(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.path}: index {i} out of range for {len(self)} samples")
        return i % len(self)

    def members(self, i: int) -> dict[str, bytes]:
        """Sample i as the tar's members (meta.json and the bundles, encoded again)."""
        from kraken.format.members import encode_members

        return encode_members(self.sample(i, sparse=True))

    def sample(
        self,
        i: int,
        *,
        sparse: bool = False,
        buffers: RasterBuffers | None = None,
        contents: tuple[str, ...] | None = None,
        map_points: bool = False,
    ) -> Sample:
        """Sample i, its raster dense or as Sample.sparse_raster, its map as roadgraph and
        signals or as Sample.map_points (`map_points`), only `contents` of it when given (the
        arrays of the rest are not read).

        Raises:
          IndexError: i out of range.
          FormatError: the sample's arrays break the contract (named by store and index).
        """
        i = self._check(i)
        where = f"{self.path}[{i}] {self.scenario_ids[i]}"
        meta = self.meta[i]
        held = meta.get("contents", [])
        kept = held if contents is None else [c for c in held if c in contents]
        if not kept:
            raise FormatError(f"{where}: holds {held}, none of the {list(contents or ())} asked for")
        meta = {**meta, "contents": kept}
        row = self._rows
        a = int(self._counts["num_agents"][i])
        fields: dict = {name: row[name](i)[:a] for name in _AGENT_ROWS}
        fields["history"] = np.ascontiguousarray(row["history"](i)[:a].transpose(0, 2, 1))
        fields["future"] = fields["future_valid"] = None
        if "future" in row:
            fields["future"] = np.ascontiguousarray(row["future"](i)[:a].transpose(0, 2, 1))
            fields["future_valid"] = row["future_valid"](i)[:a]
        fields.update(raster_map=None, raster_velocity=None)
        if "rasters" in kept:
            k, v = int(self._counts["raster_map_count"][i]), int(self._counts["raster_velocity_count"][i])
            raster = SparseRaster(
                int(meta["raster_size"]),
                row["raster_map_index"](i)[:k],
                row["raster_map_value"](i)[:k],
                row["raster_velocity_index"](i)[:v],
                row["raster_velocity_value"](i)[:v],
            )
            if sparse:
                fields["sparse_raster"] = raster
            else:
                fields.update(dense_from_sparse(raster, buffers))
        if "vectors" in kept and map_points:
            fields["map_points"] = self._map_points(i)
        elif "vectors" in kept:
            fields["roadgraph"], fields["signals"] = self._vectors(i, where)
        sample = Sample(scenario_id=self.scenario_ids[i], meta=meta, **fields)
        sample.validate(where)
        return sample

    def _map_points(self, i: int) -> MapPoints:
        row = self._rows
        m = int(self._counts["map_feature_count"][i])
        count = row["map_point_count"](i)[:m]
        units = row["map_points"](i)[:, : int(count.sum())] * POINT_SCALE
        step, jump = point_increments(np.round(units, out=units).T, count)
        return MapPoints(step, jump, count, row["map_kind"](i)[:m], row["map_type"](i)[:m])

    def _vectors(self, i: int, where: str) -> tuple[RoadGraph, TrafficSignals]:
        row = self._rows
        m = int(self._counts["map_feature_count"][i])
        per_feature = {
            name: row[f"map_{name}"](i)[:m]
            for name in ("id", "kind", "type", "point_count", "speed_limit_mph", "interpolating")
        }
        points = _ragged(per_feature["point_count"], row["map_points"](i).T, where, "map_point_count")
        links = {
            name: _ragged(row[f"map_{name}_count"](i)[:m], row[f"map_{name}"](i), where, f"map_{name}_count")
            for name in ROADGRAPH_LINKS
        }
        roadgraph = RoadGraph(
            id=per_feature["id"],
            kind=per_feature["kind"],
            type=per_feature["type"],
            points=points,
            speed_limit_mph=per_feature["speed_limit_mph"],
            interpolating=per_feature["interpolating"],
            **links,
        )
        lane = _ragged(row["signal_count"](i), row["signal_lane"](i), where, "signal_count")
        s = len(lane.values)
        signals = TrafficSignals(
            lane=lane,
            state=row["signal_state"](i)[:s],
            stop_point=np.ascontiguousarray(row["signal_stop_point"](i)[:s]),
        )
        return roadgraph, signals

    def __getitem__(self, i: int) -> Sample:
        return self.sample(i)


def _ragged(counts: np.ndarray, values: np.ndarray, where: str, name: str) -> Ragged:
    """The first sum(counts) rows of a padded values array as a Ragged of those counts."""
    offsets = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=offsets[1:])
    if (counts < 0).any() or offsets[-1] > len(values):
        raise FormatError(f"{where}: {name} should be non-negative counts summing to at most {len(values)}")
    return Ragged(offsets, values[: offsets[-1]])
