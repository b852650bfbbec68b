"""One shard of samples as a Zarr store (v2 on-disk format), for random access by index or id.

Layout of a store (N samples, M agents in all; docs/FORMAT.md, "Zarr"), contract v5:
    .zattrs           {"kraken_contract_version": 5, "num_samples": N, "meta": [meta of each
                       sample, in order], "bundle_arrays": the bundle arrays below that the store
                       holds, in member_offsets' column order, plus the writer's attrs (config
                       hash, split, ...)}
    raster_ktb        uint8 (R,): every sample's raster.ktb bundle (the tar member's bytes),
                       back to back; no compressor (the bundles are zstd); chunk_bytes(R)
                       chunks: the fewest of at most MAX_CHUNK_BYTES, of equal size (zarr pads
                       the last chunk of an uncompressed array to full size: this keeps the
                       padding under one byte per chunk)
    agents_ktb        uint8 (G,): every sample's agents.ktb bundle, the same way
    map_ktb           uint8 (V,): every sample's map.ktb bundle, the same way
    member_offsets    int64 (N + 1, B): sample i's bundle of column c (bundle_arrays[c]) is
                       <array>[o[i, c]:o[i + 1, c]]
raster_ktb is there when the samples' meta.contents holds "rasters", map_ktb when it holds
"vectors" (all samples of a store have the same contents).
    agent_offsets     int64 (N + 1,): sample i owns agents agent_offsets[i]:agent_offsets[i+1]
    type, is_predict, is_interest
                      int8 / bool / bool (M,): those agents' type, tracks_to_predict and
                       objects_of_interest masks (INDEX_AGENT_ARRAYS), so that an agent view or
                       a catalogue is built without decoding a bundle
The index arrays are zstd level 3, one chunk. A sample read from the store is therefore the
same Sample, bit for bit, as one read from the tar. zarr 2.18 writes and reads it, zarr 3 reads
it (and writes it with zarr_format=2).

Reading one sample costs two ranged reads of the local chunk files (`ZarrShard` reads them with
os.pread when a bundle array has the layout above, and through zarr otherwise, e.g. a store
re-chunked or compressed by another tool) and the decode of the two bundles.

Writes go to `<path>.partial` and are renamed into place, so a store that exists is complete.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np

from kraken.errors import FormatError
from kraken.format.members import RasterBuffers, decode_meta, encode_members, sample_from_bundles
from kraken.format.sample import CONTRACT_VERSION, Sample

__all__ = ["write_zarr_shard", "ZarrShard", "MAX_CHUNK_BYTES", "BUNDLE_ARRAYS", "INDEX_AGENT_ARRAYS", "chunk_bytes"]

MAX_CHUNK_BYTES = 1 << 24
BUNDLE_ARRAYS = ("raster_ktb", "agents_ktb", "map_ktb")  # those a store holds: the columns of member_offsets
_SUFFIX = {"raster_ktb": "raster.ktb", "agents_ktb": "agents.ktb", "map_ktb": "map.ktb"}
INDEX_AGENT_ARRAYS = {"type": np.int8, "is_predict": np.bool_, "is_interest": np.bool_}


def chunk_bytes(length: int) -> int:
    """The chunk size of a bundle array of `length` bytes (see the module docstring)."""
    count = max(1, -(-length // MAX_CHUNK_BYTES))
    return max(1, -(-length // count))


def _zarr_major() -> int:
    import zarr

    return int(zarr.__version__.split(".")[0])


def _create(group, name: str, data: np.ndarray, chunks: tuple, compress: bool = True):
    import numcodecs

    compressor = numcodecs.Zstd(level=3) if compress else None
    if _zarr_major() >= 3:
        array = group.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunks,
                                   compressors=compressor, fill_value=0)
    else:
        array = group.create_dataset(name, shape=data.shape, dtype=data.dtype, chunks=chunks, compressor=compressor,
                                     fill_value=0)
    if data.size:
        array[...] = data
    return array


def write_zarr_shard(path: str, samples, attrs: dict | None = None, num_samples: int | None = None) -> int:
    """Writes samples, in order, as one store at `path` (a local directory).

    Args:
      samples: an iterable of Samples, or of their members (dicts suffix -> bytes, as
        kraken.format.encode_members gives them: a writer that has them need not encode
        twice); consumed once.
      attrs: extra store attributes (config hash, split, ...).
      num_samples: accepted for callers of contract v2's writer, which preallocated; unused.

    Returns:
      The number of samples written.

    Raises:
      FormatError: no samples, or samples whose members break the contract.
    """
    import zarr

    from kraken.format.bundle import decode_bundle

    del num_samples
    tmp = f"{path}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    metas: list[dict] = []
    bundles: dict[str, list] | None = None  # the bundle arrays of the first sample's contents
    agents, index = [0], {name: [] for name in INDEX_AGENT_ARRAYS}
    for item in samples:
        members = encode_members(item) if isinstance(item, Sample) else item
        meta = decode_meta(members["meta.json"], f"{path}: meta.json")
        if meta.get("contract_version") != CONTRACT_VERSION:
            raise FormatError(f"{path}: sample {meta.get('scenario_id')!r} has contract version "
                              f"{meta.get('contract_version')!r}, this writer writes {CONTRACT_VERSION}")
        if bundles is None:
            bundles = {name: [] for name in BUNDLE_ARRAYS if _SUFFIX[name] in members}
        if set(bundles) != {name for name in BUNDLE_ARRAYS if _SUFFIX[name] in members}:
            raise FormatError(f"{path}: sample {meta.get('scenario_id')!r} has members {sorted(members)}, the "
                              f"store's first sample {sorted(_SUFFIX[n] for n in bundles)}: one store, one contents")
        for name in bundles:
            bundles[name].append(members[_SUFFIX[name]])
        arrays = item if isinstance(item, Sample) else decode_bundle(
            members["agents.ktb"], where=f"{path}: {meta.get('scenario_id')}.agents.ktb")
        for name, dtype in INDEX_AGENT_ARRAYS.items():
            index[name].append(np.asarray(arrays[name] if isinstance(arrays, dict) else getattr(arrays, name), dtype))
        agents.append(agents[-1] + len(index["type"][-1]))
        metas.append(meta)
    if not metas:
        raise FormatError(f"{path}: a shard needs at least one sample")
    group = zarr.open_group(tmp, mode="w", **({"zarr_format": 2} if _zarr_major() >= 3 else {}))
    offsets = np.zeros((len(metas) + 1, len(bundles)), np.int64)
    for column, name in enumerate(bundles):
        np.cumsum([len(b) for b in bundles[name]], out=offsets[1:, column])
        data = np.frombuffer(b"".join(bundles[name]), np.uint8)
        _create(group, name, data, (chunk_bytes(len(data)),), compress=False)
    _create(group, "member_offsets", offsets, offsets.shape)
    _create(group, "agent_offsets", np.array(agents, np.int64), (len(agents),))
    for name, parts in index.items():
        data = np.concatenate(parts)
        _create(group, name, data, (max(1, len(data)),))
    group.attrs.update({**(attrs or {}), "kraken_contract_version": CONTRACT_VERSION,
                        "num_samples": len(metas), "meta": metas, "bundle_arrays": list(bundles)})
    shutil.rmtree(path, ignore_errors=True)
    os.replace(tmp, path)
    return len(metas)


class _Bundles:
    """Byte ranges of one uint8 bundle array: ranged reads of its chunk files (os.pread, or one
    ranged GET through fsspec for a URL) when the array has the writer's layout (1-d uint8, no
    compressor or filters), zarr's own reading otherwise."""

    def __init__(self, group, root: str, name: str, fs=None):
        self.name, self.fs = name, fs
        self.dir = os.path.join(root, name) if fs is None else f"{root}/{name}"
        self.array = group[name]
        self.chunk = None
        try:
            if fs is None:
                with open(os.path.join(self.dir, ".zarray"), "rb") as f:
                    spec = json.load(f)
            else:
                spec = json.loads(fs.cat_file(f"{self.dir}/.zarray"))
        except (OSError, ValueError):
            spec = {}
        if (spec.get("zarr_format") == 2 and spec.get("dtype") == "|u1" and spec.get("compressor") is None
                and not spec.get("filters") and len(spec.get("chunks", ())) == 1 and spec.get("order") == "C"):
            self.chunk = int(spec["chunks"][0])
            self.fill = bytes([int(spec.get("fill_value") or 0)])
        self.length = int(self.array.shape[0])

    def read(self, a: int, b: int) -> bytes:
        if self.chunk is None:
            return self.array[a:b].tobytes()
        parts = []
        for k in range(a // self.chunk, (b - 1) // self.chunk + 1):  # b > a: bundles are never empty
            start = max(a, k * self.chunk) - k * self.chunk
            stop = min(b, (k + 1) * self.chunk) - k * self.chunk
            try:
                data = self._read_range(k, start, stop)
            except FileNotFoundError:  # zarr leaves out a chunk that is all fill value
                parts.append(self.fill * (stop - start))
                continue
            if len(data) != stop - start:
                raise FormatError(f"{self.dir}/{k}: chunk is {start + len(data)} bytes, shorter than its "
                                  f"{stop} the offsets need")
            parts.append(data)
        return parts[0] if len(parts) == 1 else b"".join(parts)

    def _read_range(self, k: int, start: int, stop: int) -> bytes:
        if self.fs is not None:
            return self.fs.cat_file(f"{self.dir}/{k}", start=start, end=stop)
        fd = os.open(os.path.join(self.dir, str(k)), os.O_RDONLY)
        try:
            return os.pread(fd, stop - start, start)
        finally:
            os.close(fd)


class ZarrShard:
    """Reads samples from one store written by write_zarr_shard.

    Raises:
      FormatError: the store is missing, of an unknown contract version, or incomplete.
    """

    def __init__(self, path: str):
        import zarr

        self.path = str(path)
        fs, root = None, self.path
        if "://" in self.path:  # an object store, through fsspec (s3fs, gcsfs)
            import fsspec

            fs, root = fsspec.core.url_to_fs(self.path)
        if not (os.path.isdir(root) if fs is None else fs.exists(f"{root}/.zgroup")):
            raise FormatError(f"{self.path}: no Zarr shard here")
        try:
            self._group = zarr.open_group(self.path, mode="r")
            attrs = dict(self._group.attrs)
        except Exception as err:  # zarr raises several types for a broken store
            raise FormatError(f"{self.path}: not a readable Zarr store ({err})") from None
        version = attrs.get("kraken_contract_version")
        if version != CONTRACT_VERSION:
            raise FormatError(f"{self.path}: contract version {version!r} is not supported (this reader knows "
                              f"version {CONTRACT_VERSION}); re-run the pipeline")
        self.attrs = attrs
        self.meta = attrs.get("meta")
        if not isinstance(self.meta, list) or attrs.get("num_samples") != len(self.meta):
            raise FormatError(f"{self.path}: .zattrs should hold num_samples and a list of that many metas")
        self.scenario_ids = [m["scenario_id"] for m in self.meta]
        self._index = {sid: i for i, sid in enumerate(self.scenario_ids)}
        n = len(self.meta)
        names = attrs.get("bundle_arrays")
        if not isinstance(names, list) or "agents_ktb" not in names or not set(names) <= set(BUNDLE_ARRAYS):
            raise FormatError(f"{self.path}: .zattrs bundle_arrays should list agents_ktb and any of {BUNDLE_ARRAYS}, "
                              f"got {names!r}")
        try:
            self._bundles = [_Bundles(self._group, root, name, fs) for name in names]
            self._members = self._group["member_offsets"][:]
            self._offsets = self._group["agent_offsets"][:]
            self._index_arrays = {name: self._group[name][:] for name in INDEX_AGENT_ARRAYS}
        except (KeyError, FileNotFoundError) as err:
            raise FormatError(f"{self.path}: lacks an array of contract v{CONTRACT_VERSION} ({err})") from None
        m = self._members
        if (m.shape != (n + 1, len(names)) or m.dtype != np.int64 or (m[0] != 0).any()
                or (np.diff(m, axis=0) <= 0).any() or [b.length for b in self._bundles] != m[-1].tolist()):
            raise FormatError(f"{self.path}: member_offsets should be int64 ({n + 1}, {len(names)}), increasing from "
                              f"0 to the lengths of {tuple(names)}, got {m.dtype} {m.shape}")
        self._column = {name: column for column, name in enumerate(names)}
        o = self._offsets
        counts = {len(a) for a in self._index_arrays.values()}
        if o.shape != (n + 1,) or o[0] != 0 or (np.diff(o) < 0).any() or counts != {int(o[-1])}:
            raise FormatError(f"{self.path}: agent_offsets should be ({n + 1},) from 0 to the agents of "
                              f"{tuple(INDEX_AGENT_ARRAYS)} ({sorted(counts)}), got {o.shape} ending at {o[-1:]}")

    def __len__(self) -> int:
        return len(self.meta)

    @property
    def agent_offsets(self) -> np.ndarray:
        """int64 (N + 1,): sample i owns agents agent_offsets[i]:agent_offsets[i+1]."""
        return self._offsets

    @property
    def is_predict(self) -> np.ndarray:
        """bool (M,): every sample's is_predict, back to back (see agent_offsets)."""
        return self._index_arrays["is_predict"]

    def stored_agent_array(self, name: str) -> np.ndarray:
        """One stored agent array (kraken.format.members.STORED_AGENT_ARRAYS) of every sample,
        back to back (see agent_offsets): from the index arrays for INDEX_AGENT_ARRAYS, else by
        decoding every sample's agents bundle."""
        from kraken.format.bundle import decode_bundle

        if name in self._index_arrays:
            return self._index_arrays[name]
        parts = []
        c = self._column["agents_ktb"]
        for i in range(len(self)):
            raw = self._bundles[c].read(int(self._members[i, c]), int(self._members[i + 1, c]))
            stored = decode_bundle(raw, where=f"{self.path}[{i}] {self.scenario_ids[i]}.agents.ktb")
            if name not in stored:
                raise KeyError(f"{self.path}: no stored agent array {name!r}")
            parts.append(stored[name])
        return np.concatenate(parts)

    def index_of(self, scenario_id: str) -> int:
        if scenario_id not in self._index:
            raise KeyError(f"{self.path}: no scenario {scenario_id!r}")
        return self._index[scenario_id]

    def _check(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.path}: index {i} out of range for {len(self)} samples")
        return i % len(self)

    def members(self, i: int) -> dict[str, bytes]:
        """Sample i's members as the tar holds them (meta.json from .zattrs, keys sorted)."""
        i = self._check(i)
        meta = json.dumps(self.meta[i], sort_keys=True, separators=(",", ":")).encode()
        out = {"meta.json": meta}
        for column, bundles in enumerate(self._bundles):
            out[_SUFFIX[bundles.name]] = bundles.read(int(self._members[i, column]), int(self._members[i + 1, column]))
        return out

    def sample(self, i: int, *, sparse: bool = False, buffers: RasterBuffers | None = None,
               contents: tuple[str, ...] | None = None) -> Sample:
        """Sample i, its raster dense or as Sample.sparse_raster, only `contents` of it when given
        (see kraken.format.decode_members: the bundles of the rest are not even read).

        Raises:
          IndexError: i out of range.
          FormatError: the sample's bundles break the contract (named by store and index).
        """
        i = self._check(i)
        m = self._members
        wanted = {"agents_ktb": True, "raster_ktb": contents is None or "rasters" in contents,
                  "map_ktb": contents is None or "vectors" in contents}
        bundles = {b.name: b.read(int(m[i, c]), int(m[i + 1, c])) for c, b in enumerate(self._bundles)
                   if wanted[b.name]}
        return sample_from_bundles(self.meta[i], bundles.get("raster_ktb"), bundles["agents_ktb"], bundles.get("map_ktb"),
                                   where=f"{self.path}[{i}] {self.scenario_ids[i]}", buffers=buffers, sparse=sparse,
                                   contents=contents)

    def __getitem__(self, i: int) -> Sample:
        return self.sample(i)
