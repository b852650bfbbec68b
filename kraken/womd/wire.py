"""Protocol-buffer wire format: a plain field reader, packed varints, and bulk writers (numpy).

Reading many messages at once, in any field order, is kraken.womd.bulk's (compiled); the
field reader here is the pure-Python path that names the fault in malformed bytes.

Wire format (https://protobuf.dev/programming-guides/encoding/): a message is a sequence of
fields `tag value` where tag = varint(field_number << 3 | wire_type); wire types 0 varint,
1 fixed64, 2 length-delimited (varint length, then bytes), 5 fixed32. Groups (3, 4) are not
used by WOMD and are rejected.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "WireError",
    "VARINT",
    "FIXED64",
    "LEN",
    "FIXED32",
    "read_varint",
    "next_field",
    "fields",
    "KINDS",
    "decode_varint_stream",
    "encode_varint",
    "encode_packed_varints",
    "tag",
    "len_field",
    "varint_field",
    "encode_columns",
    "length_prefixed",
]

VARINT, FIXED64, LEN, FIXED32 = 0, 1, 2, 5


class WireError(ValueError):
    """Bytes that are not a well-formed protobuf message; `offset` is where reading failed."""

    def __init__(self, reason: str, offset: int):
        super().__init__(f"{reason} at byte {offset}")
        self.reason = reason
        self.offset = offset


def read_varint(buf: bytes, pos: int, end: int) -> tuple[int, int]:
    """Reads one varint at `pos`; returns (value, position after it)."""
    if pos >= end:
        raise WireError("truncated varint", pos)
    b = buf[pos]
    if b < 0x80:
        return b, pos + 1
    value, shift = b & 0x7F, 7
    pos += 1
    while True:
        if pos >= end or shift > 63:
            raise WireError("truncated or overlong varint", pos)
        b = buf[pos]
        value |= (b & 0x7F) << shift
        pos += 1
        if b < 0x80:
            return value, pos
        shift += 7


def next_field(buf: bytes, pos: int, end: int) -> tuple[int, int, int, int, int]:
    """Reads the field at `pos` of a message ending at `end`.

    Returns:
      (field_number, wire_type, value_start, value_end, next_pos): the value's byte span is the
      varint, the fixed bytes, or for LEN the payload after the length.
    """
    tag = buf[pos]
    if tag < 0x80:
        pos += 1
    else:
        tag, pos = read_varint(buf, pos, end)
    number, wire_type = tag >> 3, tag & 7
    if number == 0:
        raise WireError("field number 0", pos)
    if tag >> 32:  # as the official parser: tags are 32-bit
        raise WireError(f"field number {number} out of range", pos)
    if wire_type == VARINT:
        start = pos
        if pos < end and buf[pos] < 0x80:
            pos += 1
        else:
            _, pos = read_varint(buf, pos, end)
        return number, VARINT, start, pos, pos
    if wire_type == LEN:
        if pos < end and buf[pos] < 0x80:
            length = buf[pos]
            pos += 1
        else:
            length, pos = read_varint(buf, pos, end)
        if pos + length > end:
            raise WireError(f"field {number} runs {pos + length - end} bytes past its message", pos)
        return number, LEN, pos, pos + length, pos + length
    if wire_type == FIXED64:
        if pos + 8 > end:
            raise WireError(f"truncated fixed64 field {number}", pos)
        return number, FIXED64, pos, pos + 8, pos + 8
    if wire_type == FIXED32:
        if pos + 4 > end:
            raise WireError(f"truncated fixed32 field {number}", pos)
        return number, FIXED32, pos, pos + 4, pos + 4
    raise WireError(f"unsupported wire type {wire_type} for field {number}", pos)


def fields(buf: bytes, pos: int, end: int):
    """Yields (field_number, wire_type, value_start, value_end) for each field in buf[pos:end]."""
    while pos < end:
        number, wire_type, a, b, pos = next_field(buf, pos, end)
        yield number, wire_type, a, b


# Column kinds for encode_columns and kraken.womd.bulk.decode_columns: wire type and numpy dtype.
KINDS = {
    "double": (FIXED64, np.float64),
    "float": (FIXED32, np.float32),
    "int64": (VARINT, np.int64),
    "int32": (VARINT, np.int32),
    "enum": (VARINT, np.int8),
    "bool": (VARINT, np.bool_),
    "message": (LEN, np.int64),
}


def decode_varint_stream(arr: np.ndarray, starts: np.ndarray, ends: np.ndarray):
    """Decodes packed varint fields (each span a run of varints) in one pass.

    WOMD's varints are flags, types and ids (one or two bytes), timestamps (three or four) and
    -1 (ten bytes: nine 0xff, then 0x01); each size class is read with a few whole-array
    operations, and any other ten-byte value (large or negative) byte by byte.

    Returns:
      (values, counts): int64 values of all spans in order and the count per span.

    Raises:
      WireError: a span does not end on a varint boundary, or a varint is longer than ten bytes.
    """
    starts = np.asarray(starts, np.int64)
    ends = np.asarray(ends, np.int64)
    if len(starts) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    data = np.concatenate([arr[a:b] for a, b in zip(starts.tolist(), ends.tolist())])
    bounds = np.zeros(len(starts) + 1, np.int64)
    np.cumsum(ends - starts, out=bounds[1:])
    if len(data) == 0:
        return np.zeros(0, np.int64), np.zeros(len(starts), np.int64)
    is_last = data < 0x80
    nonempty = bounds[1:] > bounds[:-1]
    if not is_last[bounds[1:][nonempty] - 1].all():
        raise WireError("packed varints cut short", int(starts[0]))
    last = np.flatnonzero(is_last)
    first = np.empty_like(last)
    first[0] = 0
    first[1:] = last[:-1] + 1
    size = last - first + 1
    values = data[last].astype(np.int64)
    if size.max() > 1:
        long_ = np.flatnonzero(size > 1)
        ls, lf, ll = size[long_], first[long_], last[long_]
        ten = (ls == 10) & (data[ll] == 1)
        if ten.any():
            # -1: the first eight bytes read as one all-ones word, and the ninth is 0xff too.
            padded = np.concatenate([data, np.zeros(8, np.uint8)])
            words = np.ndarray((len(data) + 1,), "<u8", padded, 0, (1,))
            ten &= (words[np.where(ten, lf, 0)] == np.uint64(2**64 - 1)) & (
                data[np.minimum(lf + 8, len(data) - 1)] == 0xFF
            )
        short = ls <= 9
        acc = np.zeros(len(long_), np.int64)
        for k in range(int(ls[short].max(initial=1))):
            inside = short & (k < ls)
            acc[inside] |= (data[lf[inside] + k].astype(np.int64) & 0x7F) << (7 * k)
        acc[ten] = -1
        other = ~short & ~ten
        if other.any():
            rows = long_[other]
            acc[other] = _decode_long_varints(data, first[rows], last[rows] + 1, int(starts[0]))
        values[long_] = acc
    counts = np.diff(np.searchsorted(last, bounds))
    return values, counts


def _decode_long_varints(data: np.ndarray, first: np.ndarray, stop: np.ndarray, where: int) -> np.ndarray:
    """int64 values of the varints data[first[i]:stop[i]], byte by byte (any length up to ten)."""
    lengths = stop - first
    total = int(lengths.sum())
    offsets = np.zeros(len(first) + 1, np.int64)
    np.cumsum(lengths, out=offsets[1:])
    varint_of_byte = np.repeat(np.arange(len(first)), lengths)
    k = np.arange(total) - offsets[varint_of_byte]
    if np.any(k > 9):
        raise WireError("overlong varint", where)
    # Byte k of its varint contributes (b & 0x7f) << 7k.
    byte = data[k + first[varint_of_byte]].astype(np.uint64)
    contrib = (byte & np.uint64(0x7F)) << (k.astype(np.uint64) * np.uint64(7))
    return np.add.reduceat(contrib, offsets[:-1]).view(np.int64)


def encode_varint(value: int) -> bytes:
    """One varint; negative values as 10-byte two's complement, as protobuf writes int32/int64."""
    value &= (1 << 64) - 1
    out = bytearray()
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def encode_packed_varints(values) -> bytes:
    """The payload of a packed repeated varint field: the values' varints back to back."""
    vb, vl = _varint_bytes(np.asarray(values, np.int64))
    keep = np.arange(vb.shape[1])[None, :] < vl[:, None]
    return vb[keep].tobytes()


def tag(number: int, wire_type: int) -> bytes:
    """A field's tag."""
    return encode_varint((number << 3) | wire_type)


def len_field(number: int, payload: bytes) -> bytes:
    """A length-delimited field: tag, length, payload."""
    return tag(number, LEN) + encode_varint(len(payload)) + payload


def varint_field(number: int, value: int) -> bytes:
    """A varint field: tag, value."""
    return tag(number, VARINT) + encode_varint(int(value))


def _varint_bytes(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Varint-encodes many values; returns ((n, 10) uint8 bytes, lengths)."""
    v = values.astype(np.int64).view(np.uint64)
    groups = (v[:, None] >> (np.arange(10, dtype=np.uint64) * np.uint64(7))[None, :]) & np.uint64(0x7F)
    nonzero = (v[:, None] >> (np.arange(1, 11, dtype=np.uint64) * np.uint64(7))[None, :]) != 0
    length = 1 + nonzero[:, :9].sum(axis=1)
    cont = np.arange(10)[None, :] < (length[:, None] - 1)
    return (groups | (cont * 0x80).astype(np.uint64)).astype(np.uint8), length


def encode_columns(columns, schema, present=None) -> tuple[np.ndarray, np.ndarray]:
    """Serialises many messages of one type at once (the inverse of bulk.decode_columns).

    Args:
      columns: maps name to an (n,) array for each scalar field of `schema`, or for a "message"
        field to a list of n bytes objects (the already serialised sub-messages).
      schema: (name, field_number, kind) in increasing field number, field numbers < 16.
      present: optional maps name to a bool (n,) mask of fields to write; a field without a mask
        is written in every message (proto2 explicit presence, as WOMD's writer sets them).

    Returns:
      (data, offsets): the concatenated message payloads (uint8) and int64 (n + 1,) offsets.
    """
    present = present or {}
    first = schema[0][0]
    n = len(columns[first])
    parts = []  # per field: (mask, (n_present, width) bytes, lengths)
    sizes = np.zeros(n, np.int64)
    for name, number, kind in schema:
        wire_type, dtype = KINDS[kind]
        tag = (number << 3) | wire_type
        mask = present.get(name)
        mask = np.ones(n, bool) if mask is None else np.asarray(mask, bool)
        if kind == "message":
            blobs = [b for b, m in zip(columns[name], mask) if m]
            lens = np.array([len(b) for b in blobs], np.int64)
            lbytes, lsize = _varint_bytes(lens)
            width = int((1 + lsize + lens).max()) if len(blobs) else 1
            body = np.zeros((len(blobs), width), np.uint8)
            body[:, 0] = tag
            for i, (b, ls) in enumerate(zip(blobs, lsize)):
                body[i, 1 : 1 + ls] = lbytes[i, :ls]
                body[i, 1 + ls : 1 + ls + len(b)] = np.frombuffer(b, np.uint8)
            length = 1 + lsize + lens
        else:
            values = np.asarray(columns[name])[mask]
            if wire_type in (FIXED64, FIXED32):
                raw = values.astype(np.dtype(dtype).newbyteorder("<")).view(np.uint8).reshape(len(values), -1)
                body = np.concatenate([np.full((len(values), 1), tag, np.uint8), raw], axis=1)
                length = np.full(len(values), body.shape[1], np.int64)
            else:
                vb, vl = _varint_bytes(values.astype(np.int64))
                body = np.concatenate([np.full((len(values), 1), tag, np.uint8), vb], axis=1)
                length = 1 + vl
        parts.append((mask, body, length))
        sizes[mask] += length
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(sizes, out=offsets[1:])
    out = np.zeros(int(offsets[-1]), np.uint8)
    cursor = offsets[:-1].copy()
    for mask, body, length in parts:
        rows = np.flatnonzero(mask)
        width = body.shape[1] if body.ndim == 2 else 0
        if len(rows) and width:
            cols = np.arange(width)
            keep = cols[None, :] < length[:, None]
            dest = cursor[rows][:, None] + cols[None, :]
            out[dest[keep]] = body[keep]
        cursor[rows] += length
    return out, offsets


def length_prefixed(data: np.ndarray, offsets: np.ndarray, tags) -> tuple[np.ndarray, np.ndarray]:
    """Turns message payloads into `tag len payload` field entries, all at once.

    Args:
      data, offsets: concatenated payloads and their (n + 1,) offsets (as encode_columns gives).
      tags: one-byte tag for all entries, or an (n,) array of them.

    Returns:
      (data, offsets) of the entries.
    """
    lengths = np.diff(offsets)
    n = len(lengths)
    lbytes, lsize = _varint_bytes(lengths)
    sizes = 1 + lsize + lengths
    out_offsets = np.zeros(n + 1, np.int64)
    np.cumsum(sizes, out=out_offsets[1:])
    out = np.zeros(int(out_offsets[-1]), np.uint8)
    head = out_offsets[:-1]
    out[head] = np.broadcast_to(np.asarray(tags, np.uint8), (n,))
    cols = np.arange(10)
    keep = cols[None, :] < lsize[:, None]
    out[(head[:, None] + 1 + cols[None, :])[keep]] = lbytes[keep]
    # Payload byte j of entry i moves from offsets[i] + j to head[i] + 1 + lsize[i] + j.
    shift = np.repeat(head + 1 + lsize - offsets[:-1], lengths)
    out[np.arange(len(data)) + shift] = data
    return out, out_offsets
