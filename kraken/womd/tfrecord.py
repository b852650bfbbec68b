"""TFRecord files (plain or GZIP) read and written with CRC checks, locally or through Beam.

Framing of each record (https://www.tensorflow.org/tutorials/load_data/tfrecord):
    uint64 length | uint32 masked_crc32c(length) | data[length] | uint32 masked_crc32c(data)
all little-endian, masked_crc = ((crc >> 15) | (crc << 17)) + 0xA282EAD8 (mod 2**32).

Why the framing is written here: tf.data needs TensorFlow, and Beam's reader
(`apache_beam.io.tfrecordio._TFRecordUtil`) is private, stops a whole file at the first bad
CRC with a message that names neither file nor record, and cannot skip a record whose data CRC
is wrong although the framing is intact. The CRC itself comes from google-crc32c (C speed).

Paths with a scheme (gs://, s3://, ...) open through Beam's FileSystems, so they work wherever
`apache-beam[gcp]` (or the matching extra) is installed; plain paths open directly.
"""

from __future__ import annotations

import dataclasses
import gzip
import os
import struct
from collections.abc import Callable, Iterable, Iterator
from typing import BinaryIO

import google_crc32c

from kraken.errors import RecordError
from kraken.paths import is_remote

__all__ = [
    "Record",
    "read_records",
    "write_records",
    "masked_crc",
    "reraise",
    "skip",
    "record_frame",
    "open_with_beam",
    "open_for_reading",
    "detect_compression",
]

_MASK_DELTA = 0xA282EAD8
_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")
GZIP_MAGIC = b"\x1f\x8b"


def masked_crc(data: bytes) -> int:
    crc = google_crc32c.value(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


@dataclasses.dataclass(frozen=True)
class Record:
    """One TFRecord: where it is and its payload.

    Attributes:
      path: the file it came from.
      index: 0-based record number in the file.
      offset: byte offset of the record's header in the (decompressed) stream.
      data: the payload.
      crc_ok: whether the data CRC matched (always True when reading with verify=True).
    """

    path: str
    index: int
    offset: int
    data: bytes
    crc_ok: bool = True


def reraise(err: RecordError) -> bool:
    """Error handler: stop by raising (the default)."""
    raise err


def skip(err: RecordError) -> bool:
    """Error handler: drop the bad record and go on where the framing allows."""
    return True


def open_with_beam(path: str) -> BinaryIO:
    """Opens any path Beam's FileSystems serves (gs://, s3://, hdfs://, local), undecompressed."""
    from apache_beam.io.filesystem import CompressionTypes
    from apache_beam.io.filesystems import FileSystems

    return FileSystems.open(path, compression_type=CompressionTypes.UNCOMPRESSED)


def open_for_reading(path: str) -> BinaryIO:
    """The default opener: Beam's FileSystems for URLs, the builtin open for local paths."""
    return open_with_beam(path) if is_remote(path) else open(path, "rb")


def detect_compression(path: str, head: bytes) -> str | None:
    """ "GZIP" when the name ends in .gz or the first bytes are the gzip magic, else None."""
    return "GZIP" if str(path).endswith(".gz") or head[:2] == GZIP_MAGIC else None


def _resolve_compression(path: str, raw: BinaryIO, compression: str | None) -> str | None:
    if compression not in ("auto", None, "GZIP"):
        raise ValueError(f"compression should be 'auto', None or 'GZIP', got {compression!r}")
    if compression != "auto":
        return compression
    head = raw.read(2)
    raw.seek(0)
    return detect_compression(path, head)


def read_records(
    path: str,
    *,
    compression: str | None = "auto",
    verify: bool = True,
    handler: Callable[[RecordError], bool] = reraise,
    opener: Callable[[str], BinaryIO] | None = None,
) -> Iterator[Record]:
    """Yields the records of one TFRecord file, streaming (one record in memory at a time).

    Args:
      path: local path or a URL that Beam's FileSystems understands.
      compression: "auto" (GZIP when the name ends in .gz or the file starts with the gzip
        magic), None or "GZIP".
      verify: check the data CRC of each record; when False, mismatches are only reported in
        Record.crc_ok. The length CRC is always checked: without it the framing is unknown.
      handler: called with a RecordError for a bad record; returns True to go on. After a bad
        length (bad length CRC, truncation, unreadable file) nothing more of the file can be
        read, so reading stops even when the handler returns True.
      opener: opens the path for binary reading; default: Beam's FileSystems for URLs
        (open_with_beam), the builtin open for local paths.

    Raises:
      RecordError: through the default handler, naming the file and record index.
    """
    path = str(path)
    try:
        raw = (opener or open_for_reading)(path)
    except (OSError, ValueError) as err:  # Beam raises ValueError for a scheme it cannot serve
        handler(RecordError("unreadable", f"cannot open: {err}", path=path))
        return
    with raw:
        try:
            stream: BinaryIO | gzip.GzipFile = raw
            if _resolve_compression(path, raw, compression) == "GZIP":
                stream = gzip.GzipFile(fileobj=raw, mode="rb")
            yield from _read_stream(stream, path, verify, handler)
        except (OSError, EOFError, gzip.BadGzipFile) as err:
            # Corrupt gzip streams surface here, in the middle of a record.
            handler(RecordError("unreadable", f"cannot read: {err}", path=path))


_READ_CHUNK = 64 << 20


def _read_up_to(stream: BinaryIO | gzip.GzipFile, length: int) -> bytes:
    """`length` bytes, or all that is left: read in chunks, so that a corrupt header whose length
    (and its CRC) claims terabytes costs the bytes that are there, not a MemoryError."""
    if length <= _READ_CHUNK:
        return stream.read(length)
    chunks, got = [], 0
    while got < length:
        chunk = stream.read(min(_READ_CHUNK, length - got))
        if not chunk:
            break
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def _read_stream(stream: BinaryIO | gzip.GzipFile, path: str, verify: bool, handler) -> Iterator[Record]:
    index = 0
    offset = 0
    while True:
        header = stream.read(_HEADER.size)
        if not header:
            return
        if len(header) < _HEADER.size:
            handler(
                RecordError(
                    "truncated",
                    f"file ends inside a record header ({len(header)} of {_HEADER.size} bytes at offset {offset})",
                    path=path,
                    record=index,
                )
            )
            return
        length, length_crc = _HEADER.unpack(header)
        if masked_crc(header[:8]) != length_crc:
            handler(
                RecordError(
                    "bad_crc",
                    f"length CRC mismatch at offset {offset}: the framing is "
                    "corrupt, the rest of the file cannot be read",
                    path=path,
                    record=index,
                    field="length",
                )
            )
            return
        data = _read_up_to(stream, length)
        footer = stream.read(_FOOTER.size)
        if len(data) < length or len(footer) < _FOOTER.size:
            handler(
                RecordError(
                    "truncated",
                    f"file ends inside the record: {len(data)} of {length} data bytes",
                    path=path,
                    record=index,
                    field="data",
                )
            )
            return
        crc_ok = masked_crc(data) == _FOOTER.unpack(footer)[0]
        if not crc_ok and verify:
            handler(
                RecordError(
                    "bad_crc", "data CRC mismatch: the record is corrupt", path=path, record=index, field="data"
                )
            )
        else:
            yield Record(path, index, offset, data, crc_ok)
        index += 1
        offset += _HEADER.size + length + _FOOTER.size


def record_frame(data: bytes) -> bytes:
    """The framed bytes of one record."""
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", masked_crc(header)) + data + struct.pack("<I", masked_crc(data))


def write_records(path: str, records: Iterable[bytes], compression: str | None = None) -> int:
    """Writes records to a TFRecord file atomically (temporary name, then rename).

    GZIP output carries no name and a zero mtime so the bytes depend only on the records.

    Returns:
      The number of records written.
    """
    if compression not in (None, "GZIP"):
        raise ValueError(f"compression should be None or 'GZIP', got {compression!r}")
    path = str(path)
    tmp = f"{path}.tmp-{os.getpid()}"
    if is_remote(path):
        from apache_beam.io.filesystem import CompressionTypes
        from apache_beam.io.filesystems import FileSystems

        raw = FileSystems.create(tmp, compression_type=CompressionTypes.UNCOMPRESSED)
    else:
        raw = open(tmp, "wb")
    count = 0
    try:
        with raw:
            out = gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) if compression else raw
            try:
                for data in records:
                    out.write(record_frame(bytes(data)))
                    count += 1
            finally:
                if compression:
                    out.close()
        if is_remote(path):
            FileSystems.rename([tmp], [path])
        else:
            os.replace(tmp, path)
    except BaseException:
        if not is_remote(path) and os.path.exists(tmp):
            os.remove(tmp)
        raise
    return count
