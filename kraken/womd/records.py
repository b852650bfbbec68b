"""WOMD records of either format (Scenario, tf.Example): which one, its scene, its scenario id.

`--input-format auto` reads each file as the format of its first record; a later record of
the other format is refused ("mixed_formats") naming its record. An explicit format refuses
records of the other one the same way, saying which format they are.
"""

from __future__ import annotations

import gzip
import io
import struct

from kraken.errors import RecordError
from kraken.scene import Scene
from kraken.womd import wire

__all__ = [
    "INPUT_FORMATS",
    "FORMATS",
    "record_format",
    "file_format",
    "resolve_format",
    "scene_from_record",
    "peek_scenario_id",
    "peek_scenario_id_at",
    "absent_channels",
    "absent_map_fields",
]

FORMATS = ("scenario", "tf_example")
INPUT_FORMATS = ("auto", *FORMATS)
_NAMES = {"scenario": "Scenario", "tf_example": "tf.Example"}
_HEAD = 16


def record_format(data: bytes, size: int | None = None) -> str:
    """ "tf_example" or "scenario", from the record's first bytes (see tf_example.is_tf_example)."""
    from kraken.womd.tf_example import is_tf_example

    return "tf_example" if is_tf_example(data, size) else "scenario"


def file_format(path: str) -> str | None:
    """The format of a TFRecord file's first record (reading only its first bytes), or None for
    an empty or unreadable file (its records, if any, report the problem when read)."""
    from kraken.womd.tfrecord import detect_compression, open_for_reading

    try:
        with open_for_reading(path) as raw:
            head = raw.read(2)
            raw.seek(0)
            stream = gzip.GzipFile(fileobj=raw) if detect_compression(path, head) == "GZIP" else raw
            header = stream.read(12)
            if len(header) < 12:
                return None
            (length,) = struct.unpack("<Q", header[:8])
            return record_format(stream.read(min(length, _HEAD)), length)
    except (OSError, EOFError, ValueError):
        return None


def resolve_format(input_format: str, path: str) -> str:
    """The format to read `path` as: `input_format`, or for "auto" its first record's."""
    if input_format not in INPUT_FORMATS:
        raise ValueError(f"input_format should be one of {', '.join(INPUT_FORMATS)}, got {input_format!r}")
    if input_format != "auto":
        return input_format
    return file_format(path) or "scenario"


def scene_from_record(
    data: bytes,
    fmt: str,
    *,
    path: str | None = None,
    record: int | None = None,
    auto: bool = False,
    stats: dict | None = None,
) -> Scene:
    """Decodes one record of a file read as `fmt` ("scenario" or "tf_example").

    Args:
      auto: `fmt` came from the file's first record (--input-format auto), which words the
        error for a record of the other format.
      stats: optional dict; "slow_messages" is set to the messages the Scenario decoder read on
        its pure-Python path (kraken.womd.decode; 0 for tf.Example records).

    Raises:
      RecordError: the record is not a usable scene, or not of the format `fmt` ("mixed_formats"
        under auto, "not_a_scenario" for an explicit format).
    """
    if stats is not None:
        stats["slow_messages"] = 0
    own = record_format(data)
    if own != fmt:
        if auto:
            raise RecordError(
                "mixed_formats",
                f"this record is a {_NAMES[own]}, but the file's first record is a "
                f"{_NAMES[fmt]} (a file must hold one format)",
                path=path,
                record=record,
            )
        raise RecordError(
            "not_a_scenario",
            f"this record is a {_NAMES[own]}, not a {_NAMES[fmt]} (--input-format {fmt}; use {own} or auto)",
            path=path,
            record=record,
        )
    if fmt == "tf_example":
        from kraken.womd.tf_example import scene_from_tf_example_bytes

        return scene_from_tf_example_bytes(data, path=path, record=record)
    from kraken.womd.decode import scene_from_scenario_bytes

    return scene_from_scenario_bytes(data, path=path, record=record, stats=stats)


def peek_scenario_id(data: bytes) -> str | None:
    """The scenario id of a record of either format, or None when it cannot be read."""
    if record_format(data) == "tf_example":
        from kraken.womd.tf_example import peek_example_scenario_id

        return peek_example_scenario_id(data)
    return peek_scenario_id_at(io.BytesIO(data), 0, len(data))


_SCENARIO_ID = 5  # waymo.open_dataset.Scenario.scenario_id
_PEEK_WINDOW = 1 << 16


def peek_scenario_id_at(raw, start: int, length: int) -> str | None:
    """The scenario id of the Scenario record whose data spans [start, start + length) of the
    file `raw`, reading only field headers up to it (in windows of _PEEK_WINDOW bytes; a value
    that leaves the window is seeked over), or None when it cannot be read.

    The walk does not assume field order (any valid encoding may put the id anywhere); in
    the order protobuf writers use (by field number) it stops after the tracks, about a third
    into a real record."""
    pos, end = start, start + length
    window, at = b"", start  # the bytes raw[at : at + len(window)]
    try:
        while pos < end:
            off = pos - at
            if off + 20 > len(window) and at + len(window) < end:  # a header is at most 20 bytes
                raw.seek(pos)
                window, at, off = raw.read(min(_PEEK_WINDOW, end - pos)), pos, 0
            limit = min(len(window), end - at)
            tag, p = wire.read_varint(window, off, limit)
            number, wire_type = tag >> 3, tag & 7
            if wire_type == wire.LEN:
                size, p = wire.read_varint(window, p, limit)
                if number == _SCENARIO_ID:
                    if at + p + size > end:
                        return None
                    if p + size <= len(window):
                        return window[p : p + size].decode("utf-8")
                    raw.seek(at + p)
                    return raw.read(size).decode("utf-8")
                pos = at + p + size
            elif wire_type == wire.VARINT:
                pos = at + wire.read_varint(window, p, limit)[1]
            elif wire_type == wire.FIXED64:
                pos = at + p + 8
            elif wire_type == wire.FIXED32:
                pos = at + p + 4
            else:
                return None
    except (wire.WireError, UnicodeDecodeError):
        return None
    return None


def absent_map_fields(fmt: str) -> tuple[str, ...]:
    """RoadGraph attributes a scene of this format does not hold (kraken.scene.RoadGraph)."""
    if fmt == "tf_example":
        from kraken.womd.tf_example import ABSENT_MAP_FIELDS

        return ABSENT_MAP_FIELDS
    return ()


def absent_channels(fmt: str) -> tuple[str, ...]:
    """Raster channels a scene of this format cannot fill (kraken.raster.CHANNEL_NAMES)."""
    if fmt == "tf_example":
        from kraken.womd.tf_example import ABSENT_CHANNELS

        return ABSENT_CHANNELS
    return ()
