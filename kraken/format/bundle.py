"""KTB1, the Kraken tensor bundle: several named numpy arrays in one zstd-compressed blob.

Byte layout (all integers little-endian):
    offset 0   4 bytes   magic b"KTB1"
    offset 4   uint32    N, length of the header
    offset 8   N bytes   header, UTF-8 JSON: {"arrays": [{"name": str, "dtype": str,
                         "shape": [int, ...], "shuffle": bool}, ...], "meta": {...}}
                         ("meta", optional: any JSON object the writer attaches)
    offset 8+N           zstd frame holding the arrays' bytes back to back, in header order,
                         each C-ordered and little-endian; an array with "shuffle" true is
                         stored byte-transposed (all first bytes of its items, then all second
                         bytes, ...), which lets zstd find the slowly varying high bytes of
                         float data.
dtype is one of DTYPES (numpy's little-endian type strings); nothing else is accepted, and
nothing is ever unpickled. Decoding checks every size against the header.
"""

from __future__ import annotations

import json
import math
import struct
import threading

import numpy as np
import zstandard

from kraken.errors import FormatError

__all__ = [
    "MAGIC",
    "DTYPES",
    "encode_bundle",
    "decode_bundle",
    "decode_bundle_meta",
    "zstd_compressor",
    "zstd_decompress",
]

MAGIC = b"KTB1"
DTYPES = ("|b1", "|i1", "|u1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "<f2", "<f4", "<f8")
_DTYPE_OF = {name: np.dtype(name) for name in DTYPES}
_HEADER_LEN = struct.Struct("<I")
# Making a zstd context costs about as much as decompressing a raster; keep one per thread
# (contexts are not thread-safe).
_local = threading.local()


def _decompressor() -> zstandard.ZstdDecompressor:
    if not hasattr(_local, "decompressor"):
        _local.decompressor = zstandard.ZstdDecompressor()
    return _local.decompressor


def zstd_compressor(level: int) -> zstandard.ZstdCompressor:
    """This thread's compressor of `level` (one frame per compress() call, content size recorded)."""
    compressors = _local.__dict__.setdefault("compressors", {})
    if level not in compressors:
        compressors[level] = zstandard.ZstdCompressor(level=level)
    return compressors[level]


def zstd_decompress(data) -> bytes:
    """One zstd frame's content (a frame that does not record its size is streamed)."""
    try:
        return _decompressor().decompress(data)
    except zstandard.ZstdError:
        return _decompressor().decompressobj().decompress(bytes(data))


def encode_bundle(
    arrays: dict[str, np.ndarray], *, shuffle: tuple[str, ...] = (), level: int = 3, meta: dict | None = None
) -> bytes:
    """Packs arrays (name -> array, in this order) into KTB1 bytes.

    Args:
      arrays: the arrays; dtypes must be in DTYPES (native byte order is converted).
      shuffle: names of arrays to store byte-transposed (float data compresses better).
      level: zstd compression level.
      meta: a JSON object stored in the header (read back with decode_bundle_meta).
    """
    header, parts = [], []
    for name, array in arrays.items():
        array = np.asarray(array)
        dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder not in ("|", "<") else array.dtype
        if dtype.str not in DTYPES:
            raise FormatError(f"array {name!r}: dtype {array.dtype} is not one of {DTYPES}")
        data = np.ascontiguousarray(array, dtype)
        do_shuffle = name in shuffle and dtype.itemsize > 1
        if do_shuffle:
            data = np.ascontiguousarray(data.view(np.uint8).reshape(-1, dtype.itemsize).T)
        header.append({"name": name, "dtype": dtype.str, "shape": list(array.shape), "shuffle": do_shuffle})
        parts.append(data.reshape(-1).view(np.uint8))
    head = json.dumps(
        {"arrays": header} if meta is None else {"arrays": header, "meta": meta}, sort_keys=True, separators=(",", ":")
    ).encode()
    # Streaming the arrays' own buffers into one frame avoids copying megabytes of raster.
    stream = zstandard.ZstdCompressor(level=level).compressobj(size=sum(p.nbytes for p in parts))
    body = [stream.compress(p.data) for p in parts if p.nbytes]
    body.append(stream.flush())
    return b"".join([MAGIC, _HEADER_LEN.pack(len(head)), head, *body])


def decode_bundle_meta(data: bytes, *, where: str = "bundle") -> dict:
    """The header's "meta" object ({} when the writer attached none), without decompressing."""
    if data[:4] != MAGIC:
        raise FormatError(f"{where}: not a KTB1 bundle (starts with {bytes(data[:4])!r})")
    try:
        (n,) = _HEADER_LEN.unpack_from(data, 4)
        meta = json.loads(bytes(data[8 : 8 + n])).get("meta", {})
    except (ValueError, AttributeError, struct.error) as err:
        raise FormatError(f"{where}: unreadable KTB1 header ({err})") from None
    if not isinstance(meta, dict):
        raise FormatError(f"{where}: the header's meta should be a JSON object, got {type(meta).__name__}")
    return meta


def decode_bundle(data: bytes, *, where: str = "bundle", names: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """Unpacks KTB1 bytes into read-only arrays (views of one decompressed buffer where possible).

    Args:
      data: the bundle.
      where: names the bundle in error messages (e.g. "shard-000001.tar: 637f...agents.ktb").
      names: only these arrays (those the bundle has); None: all. The frame is still
        decompressed whole (its checks cover every byte).

    Raises:
      FormatError: not a KTB1 bundle, an unknown dtype, or sizes that do not add up.
    """
    if data[:4] != MAGIC:
        raise FormatError(f"{where}: not a KTB1 bundle (starts with {bytes(data[:4])!r})")
    try:
        (n,) = _HEADER_LEN.unpack_from(data, 4)
        header = json.loads(bytes(data[8 : 8 + n]))["arrays"]
        specs = []
        for entry in header:
            dtype_name = str(entry["dtype"])
            if dtype_name not in _DTYPE_OF:
                raise FormatError(f"{where}: array {entry['name']!r} has dtype {dtype_name!r}, not one of {DTYPES}")
            dtype = _DTYPE_OF[dtype_name]
            shape = tuple(map(int, entry["shape"]))
            if shape and min(shape) < 0:
                raise FormatError(f"{where}: array {entry['name']!r} has a negative shape {shape}")
            specs.append(
                (str(entry["name"]), dtype, shape, math.prod(shape) * dtype.itemsize, bool(entry.get("shuffle", False)))
            )
    except FormatError:
        raise
    except (ValueError, KeyError, TypeError, struct.error) as err:
        raise FormatError(f"{where}: unreadable KTB1 header ({err})") from None
    total = sum(spec[3] for spec in specs)
    try:
        body = _decompressor().decompress(memoryview(data)[8 + n :], max_output_size=total)
    except zstandard.ZstdError as err:
        raise FormatError(f"{where}: corrupt zstd payload ({err})") from None
    if len(body) != total:
        raise FormatError(f"{where}: payload holds {len(body)} bytes, the header describes {total}")
    out, offset = {}, 0
    for name, dtype, shape, size, shuffled in specs:
        if names is not None and name not in names:
            offset += size
            continue
        if shuffled:
            out[name] = _unshuffle(np.frombuffer(body, np.uint8, size, offset), dtype).reshape(shape)
        else:
            out[name] = np.frombuffer(body, dtype, size // dtype.itemsize, offset).reshape(shape)
        offset += size
    return out


def _unshuffle(planes: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Byte-transposed data (all first bytes, then all second bytes, ...) -> a new 1-d array."""
    out = np.empty(len(planes) // dtype.itemsize, dtype)
    items = out.view(np.uint8).reshape(-1, dtype.itemsize)
    # One long copy per byte plane: a copy through the transposed (n, itemsize) view would
    # loop over itemsize bytes at a time.
    for i, plane in enumerate(planes.reshape(dtype.itemsize, -1)):
        items[:, i] = plane
    return out
