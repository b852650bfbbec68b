"""Protocol-buffer wire format, read and written in bulk with numpy.

Why not the protobuf runtime: WOMD scenarios hold ~7.5k ObjectState and ~20k MapPoint
messages; visiting each through the runtime's per-field Python attributes costs ~18 ms per
scene, against ~2 ms for the C parse itself. Here only the top-level message is walked in
Python; every other message type is decoded in bulk with numpy, all messages of a type at
once, whatever order their fields come in (scan_messages, decode_columns).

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
    "as_padded_array",
    "decode_columns",
    "scan_messages",
    "Scan",
    "chain_items",
    "len_spans",
    "values_at",
    "decode_varint_stream",
    "encode_varint",
    "encode_columns",
    "length_prefixed",
]

VARINT, FIXED64, LEN, FIXED32 = 0, 1, 2, 5

# Extra zero bytes after the buffer copy so vectorised reads never index past the end;
# every read is still checked against its message's end.
PAD = 16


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


def as_padded_array(buf: bytes) -> np.ndarray:
    """uint8 copy of `buf` with PAD zero bytes appended."""
    out = np.zeros(len(buf) + PAD, np.uint8)
    out[: len(buf)] = np.frombuffer(buf, np.uint8)
    return out


def _gather_le(arr: np.ndarray, pos: np.ndarray, nbytes: int, dtype) -> np.ndarray:
    """Reads little-endian values of `nbytes` at each position in `pos`."""
    # A view with a one-byte stride puts a (possibly unaligned) value at every byte offset,
    # so one fancy index reads them all without building an index matrix.
    dtype = np.dtype(dtype).newbyteorder("<")
    view = np.ndarray((len(arr) - nbytes + 1,), dtype, arr, 0, (1,))
    return view[pos]


_TEMPLATES_PER_LENGTH = 8
_SHIFTS = np.arange(10, dtype=np.uint64) * np.uint64(7)


def _varints_at(arr: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Decodes the varint at each position; returns (uint64 values, byte lengths, 11 if bad)."""
    first = arr[pos]
    more = np.flatnonzero(first >= 0x80)
    values = first.astype(np.uint64)
    length = np.ones(len(pos), np.int64)
    if len(more) == 0:  # the common case: enums, bools, small ints and lengths
        return values, length
    window = arr[pos[more, None] + np.arange(10)]  # the 10 bytes a varint may span
    last = window < 0x80
    found = last.any(axis=1)
    size = np.where(found, last.argmax(axis=1) + 1, 11)
    keep = np.arange(10) < size[:, None]
    values[more] = (((window & 0x7F).astype(np.uint64) << _SHIFTS) * keep).sum(axis=1, dtype=np.uint64)
    length[more] = size
    return values, length


# Column kinds for decode_columns / encode_columns: wire type and numpy dtype of the result.
KINDS = {
    "double": (FIXED64, np.float64),
    "float": (FIXED32, np.float32),
    "int64": (VARINT, np.int64),
    "int32": (VARINT, np.int32),
    "enum": (VARINT, np.int8),
    "bool": (VARINT, np.bool_),
    "message": (LEN, np.int64),
}


def decode_columns(arr: np.ndarray, starts: np.ndarray, ends: np.ndarray, schema):
    """Decodes many messages of one type at once, one column per field, in any field order.

    Fields may come in any order, repeat (the last occurrence wins) or be unknown (skipped).
    Many small messages usually share a few exact byte layouts: messages of the most common
    lengths are matched against the layout of their first member and read with one gather per
    field; the rest are walked by scan_messages.

    Args:
      arr: padded uint8 buffer (see as_padded_array).
      starts, ends: int64 (n,) payload spans of the messages.
      schema: sequence of (name, field_number, kind); kind is a key of KINDS, field numbers < 16.

    Returns:
      (columns, ok): columns maps name to an (n,) array with the proto default where the field is
      absent (for "message", the (n, 2) payload span, (-1, -1) when absent); ok is a bool (n,)
      mask of messages that are well-formed (the others need an exact error from elsewhere).
    """
    starts = np.asarray(starts, np.int64)
    ends = np.asarray(ends, np.int64)
    n = len(starts)
    columns = {
        name: np.full((n, 2), -1, np.int64) if kind == "message" else np.zeros(n, KINDS[kind][1])
        for name, _, kind in schema
    }
    ok = np.ones(n, bool)
    rest = np.arange(n)
    # Ascending messages (what serializers write) are cheapest walked with a cursor, unless
    # there are so many that templates win; other layouts take the templates.
    walk_all = 0 < n < _TEMPLATE_MIN and _ascending(arr, int(starts[0]), int(ends[0]), schema)
    if n >= 64 and not walk_all and all(kind != "message" for _, _, kind in schema):
        rest = _decode_by_templates(arr, starts, ends, schema, columns)
    if len(rest) and _ascending(arr, int(starts[rest[0]]), int(ends[rest[0]]), schema):
        rest = _decode_ascending(arr, starts, ends, schema, columns, rest)
    if len(rest):
        tags = tuple((number << 3) | KINDS[kind][0] for _, number, kind in schema)
        scan = scan_messages(arr, starts[rest], ends[rest], singular=tags)
        for (name, _, kind), pos in zip(schema, scan.last):
            if kind == "message":
                span = np.stack(len_spans(arr, pos), axis=-1)
                span[pos < 0] = -1
                columns[name][rest] = span
            else:
                columns[name][rest] = values_at(arr, pos, kind)
        ok[rest] = scan.ok
    return columns, ok


def _ascending(arr: np.ndarray, start: int, end: int, schema) -> bool:
    """Whether one message has its schema fields in schema order, each at most once, then only
    higher-numbered ones: if its first message does, the others likely do too."""
    buf = memoryview(arr)
    wanted = {number: (number << 3) | KINDS[kind][0] for _, number, kind in schema}
    top = max(wanted)
    last = 0
    try:
        for number, wire_type, _, _ in fields(buf, start, end):
            if number > top:
                last = top + 1
            elif number <= last or (number << 3) | wire_type != wanted.get(number):
                return False
            else:
                last = number
    except WireError:
        return False
    return True


def _decode_ascending(arr, starts, ends, schema, columns, rows) -> np.ndarray:
    """Fills `columns` at `rows` for the messages whose fields come in schema order, each at
    most once (what serializers write), with one cursor per message; returns the other rows."""
    if len(rows) != len(starts):
        starts, ends = starts[rows], ends[rows]
    cursor = starts.copy()
    values = []
    for name, number, kind in schema:
        wire_type, dtype = KINDS[kind]
        # A cursor at its end reads the next message's byte; one past the buffer (an overrun
        # length) reads its last byte: both are dropped by the check after.
        present = np.flatnonzero(arr[np.minimum(cursor, len(arr) - 1)] == (number << 3) | wire_type)
        present = present[cursor[present] < ends[present]]
        pos = cursor[present] + 1
        if wire_type == FIXED64 or wire_type == FIXED32:
            size = 8 if wire_type == FIXED64 else 4
            value = _gather_le(arr, pos, size, dtype)
            step = 1 + size
        elif wire_type == VARINT:
            raw, length = _varints_at(arr, pos)
            value = raw.view(np.int64).astype(dtype)
            step = 1 + length  # 11 when bad: the cursor then overruns
        else:
            length, lsize = _varints_at(arr, pos)
            begin = pos + lsize
            value = np.stack([begin, begin + np.minimum(length, np.uint64(_BIG)).astype(np.int64)], axis=-1)
            step = 1 + lsize + (value[:, 1] - begin)
        values.append((name, present, value))
        cursor[present] += step
    # Trailing fields numbered above the schema's (a neighbour's boundaries) are unknown fields
    # whatever their order among themselves: skip them.
    top = max(number for _, number, _ in schema)
    u16 = np.ndarray((len(arr) - 1,), "<u2", arr, 0, (1,))
    open_ = np.flatnonzero(cursor < ends)
    for _ in range(16):
        if not len(open_):
            break
        at = cursor[open_]
        size = _FIELD_SIZE[u16[at].astype(np.intp)]
        skip = (size < _BIG) & ((arr[at] >> 3) > top)
        open_ = open_[skip]
        cursor[open_] += size[skip]
        open_ = open_[cursor[open_] < ends[open_]]
    good = cursor == ends
    if good.all():
        for name, present, value in values:
            columns[name][rows[present]] = value
        return rows[:0]
    for name, present, value in values:
        keep = good[present]
        columns[name][rows[present[keep]]] = value[keep]
    return rows[~good]


_TEMPLATE_MIN = 2048


def _template(arr: np.ndarray, start: int, end: int, schema):
    """The byte layout of one message, fields in any order: [(field index, tag offset, value
    size)], or None when it has a field twice or one outside `schema` (then its bytes would not
    all be checked by the template)."""
    by_tag = {(number << 3) | KINDS[kind][0]: index for index, (_, number, kind) in enumerate(schema)}
    layout, seen = [], set()
    pos = start
    while pos < end:
        index = by_tag.get(int(arr[pos]))
        if index is None or index in seen:
            return None
        seen.add(index)
        wire_type = KINDS[schema[index][2]][0]
        if wire_type == FIXED64:
            size = 8
        elif wire_type == FIXED32:
            size = 4
        else:
            size = 1
            while size <= 10 and arr[pos + size] >= 0x80:
                size += 1
            if size > 10:
                return None
        layout.append((index, pos - start, size))
        pos += 1 + size
    return layout if pos == end else None


def _decode_by_templates(arr, starts, ends, schema, columns) -> np.ndarray:
    """Fills `columns` for the messages that match a common layout; returns the other rows.

    Messages of the most common lengths are matched against the layout of a first member; a
    template checks every tag byte and every varint continuation bit, so a message that matches
    has exactly that layout. A few layouts are tried per length (MapPoint's x, y, z come in 6
    orders), until one is rare: then the scan is cheaper.
    """
    n = len(starts)
    lengths = ends - starts
    done = np.zeros(n, bool)
    if lengths.max(initial=0) >= 4096:
        return np.arange(n)
    counts = np.bincount(lengths)
    for length in np.argsort(counts)[::-1][:4]:
        if counts[length] < max(16, n // 32):
            break
        candidates = lengths == length
        for _ in range(_TEMPLATES_PER_LENGTH):
            rows = np.flatnonzero(candidates & ~done)
            if len(rows) < 16:
                break
            layout = _template(arr, int(starts[rows[0]]), int(ends[rows[0]]), schema)
            if layout is None:
                break
            base = starts[rows]
            match = np.ones(len(rows), bool)
            for index, offset, size in layout:
                _, number, kind = schema[index]
                wire_type = KINDS[kind][0]
                match &= arr[base + offset] == (number << 3) | wire_type
                if wire_type == VARINT:
                    for k in range(size):
                        high = arr[base + offset + 1 + k] >= 0x80
                        match &= high if k < size - 1 else ~high
            if not match.all():
                rows, base = rows[match], base[match]
            every = len(rows) == n  # one layout for all: whole columns, no scatter
            for index, offset, size in layout:
                name, _, kind = schema[index]
                wire_type, dtype = KINDS[kind]
                if wire_type == VARINT:
                    if size == 1:
                        values = arr[base + offset + 1]
                    else:
                        values = _varints_at(arr, base + offset + 1)[0].view(np.int64)
                else:
                    values = _gather_le(arr, base + offset + 1, size, dtype)
                if every:
                    columns[name] = values.astype(dtype, copy=False)
                else:
                    columns[name][rows] = values
            done[rows] = True
            if len(rows) < 16:
                break
    return np.flatnonzero(~done)


def decode_varint_stream(arr: np.ndarray, starts: np.ndarray, ends: np.ndarray):
    """Decodes packed varint fields (each span a run of varints) in one pass.

    Returns:
      (values, counts): int64 values of all spans in order and the count per span.

    Raises:
      WireError: a span does not end on a varint boundary.
    """
    lengths = (ends - starts).astype(np.int64)
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(len(starts), np.int64)
    span_of_byte = np.repeat(np.arange(len(starts)), lengths)
    offsets = np.zeros(len(starts) + 1, np.int64)
    np.cumsum(lengths, out=offsets[1:])
    index = np.arange(total) - offsets[span_of_byte] + starts[span_of_byte]
    data = arr[index].astype(np.uint64)
    is_last = data < 0x80
    last_pos = np.flatnonzero(is_last)
    ends_in_span = offsets[1:] - 1
    if not np.all(is_last[ends_in_span[lengths > 0]]):
        raise WireError("packed varints cut short", int(starts[0]))
    first_pos = np.concatenate([[0], last_pos[:-1] + 1])
    # Byte k of its varint contributes (b & 0x7f) << 7k.
    varint_of_byte = np.cumsum(is_last) - is_last
    k = np.arange(total) - first_pos[varint_of_byte]
    if np.any(k > 9):
        raise WireError("overlong varint", int(starts[0]))
    contrib = (data & np.uint64(0x7F)) << (k.astype(np.uint64) * np.uint64(7))
    values = np.add.reduceat(contrib, first_pos) if len(first_pos) else contrib[:0]
    counts = np.bincount(span_of_byte[last_pos], minlength=len(starts))
    return values.view(np.int64), counts


def encode_varint(value: int) -> bytes:
    """One varint; negative values as 10-byte two's complement, as protobuf writes int32/int64."""
    value &= (1 << 64) - 1
    out = bytearray()
    while value >= 0x80:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _varint_bytes(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Varint-encodes many values; returns ((n, 10) uint8 bytes, lengths)."""
    v = values.astype(np.int64).view(np.uint64)
    groups = (v[:, None] >> (np.arange(10, dtype=np.uint64) * np.uint64(7))[None, :]) & np.uint64(0x7F)
    nonzero = (v[:, None] >> (np.arange(1, 11, dtype=np.uint64) * np.uint64(7))[None, :]) != 0
    length = 1 + nonzero[:, :9].sum(axis=1)
    cont = np.arange(10)[None, :] < (length[:, None] - 1)
    return (groups | (cont * 0x80).astype(np.uint64)).astype(np.uint8), length


def encode_columns(columns, schema, present=None) -> tuple[np.ndarray, np.ndarray]:
    """Serialises many messages of one type at once (the inverse of decode_columns).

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
            if wire_type == FIXED64 or wire_type == FIXED32:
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


# Order-free scanning ---------------------------------------------------------------------------
#
# A message's fields may come in any order, repeat (a singular field's last occurrence wins),
# and include fields the schema does not know (skipped by wire type). scan_messages walks many
# messages of one type in lockstep: each round reads the next field of every message still
# open, so rounds = fields per message, whatever their order. Long runs of one repeated message
# field (a track's states, a polyline's points) would make that hundreds of rounds; a run is
# instead crossed in one step, its items found beforehand by pointer doubling (_RunChains).

_BIG = 1 << 40
# When this few messages are left open, a numpy round costs more than reading their remaining
# fields one by one in Python (a lane's tail of neighbours and lane lists, say).
_PYTHON_TAIL = 32


def _field_size_table() -> np.ndarray:
    """Whole-field size (tag + value) from the field's first two bytes, indexed by their
    little-endian uint16; _BIG where more bytes must be read or the tag is not valid."""
    b, t = np.meshgrid(np.arange(256), np.arange(256), indexing="ij")
    wt, number = t & 7, t >> 3
    size = np.full((256, 256), _BIG, np.int64)
    size[wt == FIXED64] = 9
    size[wt == FIXED32] = 5
    small = b < 0x80
    size[(wt == VARINT) & small] = 2
    size[(wt == LEN) & small] = 2 + b[(wt == LEN) & small]
    size[(number == 0) | (t >= 0x80)] = _BIG
    return size.reshape(-1)


_FIELD_SIZE = _field_size_table()


# By wire type: value bytes of fixed types, whether the size adds a varint's bytes (VARINT, LEN)
# and a length (LEN); groups (3, 4) and 6, 7 are not valid here.
_WT_FIXED = np.array([0, 8, 0, 0, 0, 4, 0, 0], np.int64)
_WT_VARINT = np.array([1, 0, 1, 0, 0, 0, 0, 0], np.int64)
_WT_LENGTH = np.array([0, 0, 1, 0, 0, 0, 0, 0], np.int64)
_WT_BAD = np.array([0, 0, 0, 1, 1, 0, 1, 1], bool)


def _field_sizes_general(arr: np.ndarray, pos: np.ndarray):
    """Field sizes at `pos` read in full; returns (size, one-byte tag or 0, bad)."""
    tag, tag_len = _varints_at(arr, pos)
    tag = tag.astype(np.int64)  # at most 5 bytes when valid: no overflow
    wt = (tag & 7).astype(np.intp)
    size = tag_len + _WT_FIXED[wt]
    bad = _WT_BAD[wt] | (tag_len > 5) | ((tag >> 3) == 0)
    var = np.flatnonzero(_WT_VARINT[wt])  # the varint value or length after the tag
    if len(var):
        length, nbytes = _varints_at(arr, pos[var] + tag_len[var])
        length = np.minimum(length, np.uint64(_BIG)).astype(np.int64)
        size[var] += nbytes + _WT_LENGTH[wt[var]] * length
        bad[var] |= nbytes > 10
    return size, np.where(tag_len == 1, tag, 0), bad


class Scan:
    """What scan_messages found in n messages.

    Attributes:
      last: (len(singular), n) int64 start of the last occurrence of each singular tag (-1 absent).
      listed: tag -> (owner, pos) of every occurrence of a listed tag, in message order.
      run: (owner, pos) of every item of the run tag, in message order.
      ok: (n,) bool, messages that are a valid field sequence to their end.
    """

    def __init__(self, last, listed, run, ok):
        self.last, self.listed, self.run, self.ok = last, listed, run, ok


def scan_messages(arr: np.ndarray, starts, ends, singular=(), listed=(), run_tag: int | None = None) -> Scan:
    """Walks the fields of many messages of one type in lockstep, in any order.

    Args:
      arr: padded buffer (as_padded_array).
      starts, ends: payload spans of the messages.
      singular: one-byte tags whose last occurrence is wanted (a tag fixes the wire type: an
        occurrence with another wire type is an unknown field, as the official parser has it).
      listed: one-byte tags of which every occurrence is wanted.
      run_tag: a one-byte LEN tag of a repeated message field whose items come in long runs.

    Returns:
      A Scan. Fields with other tags, any tag size, are skipped by their wire type.
    """
    starts = np.asarray(starts, np.int64)
    ends = np.asarray(ends, np.int64)
    n = len(starts)
    walk = _Walk(arr, n, singular, listed, run_tag)
    idx = np.flatnonzero(ends > starts)
    cur, end = starts[idx], ends[idx]
    k = 0
    while len(idx):
        # Most fields' size is told by their first two bytes (one-byte tags, one-byte varints
        # and lengths); the others are read in full.
        size = _FIELD_SIZE[walk.u16[cur].astype(np.intp)]
        tag = arr[cur].astype(np.intp)
        slow = np.flatnonzero(size >= _BIG)
        if len(slow):
            size[slow], tag[slow], wrong = _field_sizes_general(arr, cur[slow])
            if wrong.any():
                walk.bad[idx[slow[wrong]]] = True
                size[slow[wrong]] = _BIG
        idx, cur, end = walk.step(idx, cur, end, size, tag, k)
        k += 1
        if 0 < len(idx) <= _PYTHON_TAIL:
            walk.finish_in_python(idx, cur, end, k)
            break
    return walk.result()


class _Walk:
    """The state of one scan_messages call; `step` reads one field of every open message."""

    def __init__(self, arr, n, singular, listed, run_tag):
        self.arr, self.n = arr, n
        self.singular, self.listed, self.run_tag = tuple(singular), tuple(listed), run_tag
        self.rows = np.zeros(256, np.intp)
        for i, tag in enumerate(self.singular):
            self.rows[tag] = (i + 1) * n
        self.is_listed = np.zeros(256, bool)
        self.is_listed[list(self.listed)] = True
        self.slots = np.full((len(self.singular) + 1) * n, -1, np.int64)
        self.u16 = np.ndarray((len(arr) - 1,), "<u2", arr, 0, (1,))
        self.bad = np.zeros(n, bool)
        self.found, self.segments = [], []

    def step(self, idx, cur, end, size, tag, k):
        self.slots[self.rows[tag] + idx] = cur
        if self.listed:
            pick = np.flatnonzero(self.is_listed[tag])
            if len(pick):
                self.found.append((idx[pick], np.full(len(pick), k), cur[pick], tag[pick]))
        if self.run_tag is not None:
            pick = np.flatnonzero(tag == self.run_tag)
            if len(pick):
                size[pick] = self._cross_runs(idx[pick], cur[pick], end[pick], size[pick], k)
        nxt = cur + size
        live = nxt < end
        if not live.all():
            over = nxt > end
            if over.any():
                self.bad[idx[over]] = True
            return idx[live], nxt[live], end[live]
        return idx, nxt, end

    def _cross_runs(self, owner, head, end, size, k):
        """Crosses the run of equal-sized items starting at each `head`; returns the bytes crossed.

        Items of one run are mostly the same size (a polyline's points, a track's valid
        states): the items that follow at that stride are checked (tag and length byte; each
        check fixes where the next item starts) and taken all at once. Where the run goes on at
        another size, the next round takes it from there.
        """
        arr = self.arr
        length = size - 2
        stride = np.where((size < _BIG) & (length < 0x80) & (arr[head + 1] == length), size, 0)
        most = (end - head) // np.maximum(stride, 1)
        count = np.ones(len(head), np.int64)
        probe = np.flatnonzero((stride > 0) & (most > 1))
        while len(probe):  # check items [count, 4 * count + 64) of the runs still going
            lo = count[probe]
            hi = np.minimum(4 * lo + 64, most[probe])
            tries = hi - lo
            which = np.repeat(np.arange(len(probe)), tries)
            j = _ranges(lo, tries)
            at = head[probe][which] + j * stride[probe][which]
            good = (arr[at] == self.run_tag) & (arr[at + 1] == length[probe][which])
            count[probe] = hi
            bad = np.flatnonzero(~good)
            if len(bad):  # the first failed check of a run ends it
                rows = which[bad]
                first = np.ones(len(bad), bool)
                first[1:] = rows[1:] != rows[:-1]
                count[probe[rows[first]]] = j[bad[first]]
                going = np.ones(len(probe), bool)
                going[rows] = False
                probe = probe[going & (hi < most[probe])]
            else:
                probe = probe[hi < most[probe]]
        self.segments.append((owner, np.full(len(owner), k), head, np.maximum(stride, size), count))
        return np.where(count > 1, count * stride, size)

    def finish_in_python(self, idx, cur, end, k) -> None:
        """Reads the remaining fields of the messages `idx` one at a time (same bookkeeping)."""
        buf = memoryview(self.arr)
        rows, listed, run_tag = self.rows, self.is_listed, self.run_tag
        found, segments = [], []
        for i, pos, stop in zip(idx.tolist(), cur.tolist(), end.tolist()):
            step = k
            try:
                while pos < stop:
                    start = pos
                    _, _, _, _, pos = next_field(buf, pos, stop)
                    tag = buf[start] if buf[start] < 0x80 else 0
                    self.slots[rows[tag] + i] = start
                    if listed[tag]:
                        found.append((i, step, start, tag))
                    if tag == run_tag:
                        size, count = pos - start, 1
                        most = (stop - start) // size
                        if size - 2 < 0x80 and buf[start + 1] == size - 2 and most > 1:
                            # Items at this stride, checked by byte-string slicing (in C).
                            span = start + most * size
                            tags = bytes(buf[start:span:size])
                            lengths = bytes(buf[start + 1:span:size])
                            count = min(most - len(tags.lstrip(tags[:1])), most - len(lengths.lstrip(lengths[:1])))
                            pos = start + count * size
                        segments.append((i, step, start, size, count))
                    step += 1
            except WireError:
                self.bad[i] = True
        if found:
            self.found.append(tuple(np.array(c, np.int64) for c in zip(*found)))
        if segments:
            self.segments.append(tuple(np.array(c, np.int64) for c in zip(*segments)))

    def result(self) -> "Scan":
        last = self.slots.reshape(len(self.singular) + 1, self.n)[1:]
        lists = {}
        if self.listed:
            parts = [np.concatenate(c) for c in zip(*self.found)] if self.found else [np.zeros(0, np.int64)] * 4
            order = np.lexsort((parts[1], parts[0]))
            owner, pos, tags = parts[0][order], parts[2][order], parts[3][order]
            for tag in self.listed:
                pick = tags == tag
                lists[tag] = (owner[pick], pos[pick])
        run = _expand_segments(self.segments) if self.run_tag is not None else None
        return Scan(last, lists, run, ~self.bad)


def chain_items(arr: np.ndarray, starts: np.ndarray, ends: np.ndarray, tag: int):
    """Positions of the items when each span is exactly a run of `tag len payload` fields with
    one-byte lengths (a track's states, what serializers write), else None (use scan_messages).

    Spans must be sorted and disjoint. Every byte equal
    to `tag` is a candidate item whose successor is `pos + 2 + len`; the candidates reached from
    the span starts must be, span by span, one chain from its start to its end.

    Returns:
      (owner, pos): the span and the field start of every item, in order.
    """
    nonempty = ends > starts
    if not nonempty.any():
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    lo, hi = int(starts[nonempty][0]), int(ends[nonempty][-1])
    if 2 * int((ends - starts)[nonempty].sum()) >= hi - lo:  # spans fill the region: read it whole
        cand = lo + np.flatnonzero(arr[lo:hi] == tag)
    else:  # spans far apart (road lines among lanes): only their bytes
        inside = _ranges(starts[nonempty], (ends - starts)[nonempty])
        cand = inside[arr[inside] == tag]
    owner = np.searchsorted(starts, cand, side="right") - 1
    inside = (owner >= 0) & (cand < ends[np.maximum(owner, 0)])
    cand, owner = cand[inside], owner[inside]
    length = arr[cand + 1].astype(np.int64)
    succ = cand + 2 + length
    run_end = ends[owner]
    keep = (length < 0x80) & (succ <= run_end) & ((succ == run_end) | (arr[np.minimum(succ, len(arr) - 1)] == tag))
    cand, owner, succ = cand[keep], owner[keep], succ[keep]
    if not len(cand):
        return None
    # Keep the candidates reached from a span start by following successors (pointer doubling:
    # after round r every candidate within 2**r items of a start is marked).
    after = np.minimum(np.searchsorted(cand, succ), len(cand) - 1)
    jump = np.where((cand[after] == succ) & (succ < ends[owner]), after, np.arange(len(cand)))
    first = np.minimum(np.searchsorted(cand, starts[nonempty]), len(cand) - 1)
    if not np.all(cand[first] == starts[nonempty]):
        return None
    member = np.zeros(len(cand), bool)
    member[first] = True
    while True:
        grown = member.copy()
        grown[jump[member]] = True
        if np.array_equal(grown, member):
            break
        member = grown
        jump = jump[jump]
    cand, owner, succ = cand[member], owner[member], succ[member]
    n = len(starts)
    counts = np.bincount(owner, minlength=n)
    first = np.zeros(n, np.int64)
    np.cumsum(counts[:-1], out=first[1:])
    has = counts > 0
    if not np.array_equal(has, nonempty) or not np.all(cand[first[has]] == starts[has]):
        return None
    same = owner[1:] == owner[:-1]
    if not np.all(succ[:-1][same] == cand[1:][same]) or not np.all(succ[first[has] + counts[has] - 1] == ends[has]):
        return None
    return owner, cand


def _expand_segments(segments):
    """(owner, pos) of every run item, in message order, from the runs the lockstep crossed."""
    if not segments:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    owner, k, head, stride, count = (np.concatenate(c) for c in zip(*segments))
    order = np.lexsort((k, owner))
    owner, head, stride, count = owner[order], head[order], stride[order], count[order]
    j = _ranges(np.zeros(len(count), np.int64), count)
    segment = np.repeat(np.arange(len(count)), count)
    return owner[segment], head[segment] + j * stride[segment]


def _ranges(first: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of arange(first[i], first[i] + counts[i])."""
    offsets = np.zeros(len(first), np.int64)
    np.cumsum(counts[:-1], out=offsets[1:])
    return np.arange(int(counts.sum())) + np.repeat(first - offsets, counts)


def len_spans(arr: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Payload (start, end) of the LEN fields with one-byte tags at `pos`."""
    length, nbytes = _varints_at(arr, pos + 1)
    start = pos + 1 + nbytes
    return start, start + length.astype(np.int64)


def values_at(arr: np.ndarray, pos: np.ndarray, kind: str) -> np.ndarray:
    """Values of the scalar fields with one-byte tags at `pos` (-1: absent, the default 0)."""
    wire_type, dtype = KINDS[kind]
    present = pos >= 0
    value = np.where(present, pos + 1, len(arr) - PAD)  # absent: read the zero padding
    if wire_type == FIXED64 or wire_type == FIXED32:
        return _gather_le(arr, value, 8 if wire_type == FIXED64 else 4, dtype)
    first = arr[value]
    if not np.any(first >= 0x80):
        return first.astype(dtype)
    values, _ = _varints_at(arr, value)
    return values.view(np.int64).astype(dtype)
