"""Protocol-buffer wire format, read and written in bulk with numpy.

Why not the protobuf runtime: WOMD scenarios hold ~7.5k ObjectState and ~20k MapPoint
messages; visiting each through the runtime's per-field Python attributes costs ~18 ms per
scene, against ~2 ms for the C parse itself. Here the few hundred outer messages are walked in
Python, and the thousands of small inner messages are decoded column by column with numpy.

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
    "decode_varint_stream",
    "decode_varint_messages",
    "walk_chains",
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


def _windows(arr: np.ndarray, width: int) -> np.ndarray:
    """(len(arr) - width + 1, width) read-only view of every `width`-byte window."""
    return np.lib.stride_tricks.as_strided(arr, (len(arr) - width + 1, width), (1, 1), writeable=False)


def _varints_at(arr: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Decodes the varint at each position; returns (uint64 values, byte lengths, 11 if bad)."""
    first = arr[pos]
    if not np.any(first >= 0x80):  # the common case: enums, bools, small ints and lengths
        return first.astype(np.uint64), np.ones(len(pos), np.int64)
    # Read only as wide a window as the longest varint needs (ids and lengths: 2-3 bytes).
    for width in (2, 3, 5, 10):
        window = _windows(arr, width)[pos]
        last = window < 0x80
        found = last.any(axis=1)
        if width == 10 or found.all():
            break
    length = np.where(found, last.argmax(axis=1) + 1, 11)
    keep = np.arange(width) < length[:, None]
    shifts = (np.arange(width, dtype=np.uint64) * np.uint64(7))[None, :]
    values = (((window.astype(np.uint64) & np.uint64(0x7F)) << shifts) * keep).sum(axis=1, dtype=np.uint64)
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
    if n >= 64 and all(kind != "message" for _, _, kind in schema):
        rest = _decode_by_templates(arr, starts, ends, schema, columns)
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

    A template checks every tag byte and every varint continuation bit of a message, so a
    message that matches has exactly that layout.
    """
    n = len(starts)
    lengths = ends - starts
    done = np.zeros(n, bool)
    if lengths.max(initial=0) < 4096:
        counts = np.bincount(lengths)
        for length in np.argsort(counts)[::-1][:4]:
            if counts[length] < max(16, n // 32):
                break
            rows = np.flatnonzero((lengths == length) & ~done)
            if len(rows) == 0:
                continue
            layout = _template(arr, int(starts[rows[0]]), int(ends[rows[0]]), schema)
            if layout is None:
                continue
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
            present = set()
            for index, offset, size in layout:
                name, _, kind = schema[index]
                present.add(name)
                wire_type, dtype = KINDS[kind]
                if wire_type == VARINT:
                    if size == 1:
                        values = arr[base + offset + 1]
                    else:
                        values = _varints_at(arr, base + offset + 1)[0].view(np.int64)
                    columns[name][rows] = values
                else:
                    columns[name][rows] = _gather_le(arr, base + offset + 1, size, dtype)
            done[rows] = True
    return np.flatnonzero(~done)


def _span_positions(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Every byte position in the spans [starts[i], ends[i]), span after span."""
    lengths = ends - starts
    first = np.zeros(len(starts), np.int64)
    np.cumsum(lengths[:-1], out=first[1:])
    return np.arange(int(lengths.sum())) + np.repeat(starts - first, lengths)


def walk_chains(arr: np.ndarray, starts: np.ndarray, ends: np.ndarray, tags):
    """Splits many runs of length-delimited fields into the items' payload spans.

    Each run buf[starts[i]:ends[i]] is expected to be a sequence of `tag len payload` items with
    one-byte tags from `tags` and lengths below 128 (ObjectState messages, lane states, a lane's
    neighbour and boundary lists). Runs must be sorted and disjoint.

    Every item position is found at once by pointer doubling: each byte holding an allowed tag is
    a candidate item whose successor is `pos + 2 + len`; following successors from the run
    starts, doubling the jump each round, marks exactly the items of every run in log2(items)
    rounds (payload bytes that happen to equal a tag are never reached).

    Args:
      tags: one tag byte or a collection of them.

    Returns:
      (item_starts, item_ends, item_tags, counts, ok): item payload spans and tags in order,
      items per run, and a bool mask of runs that followed the expected layout to their end
      (items of the other runs are left out: decode those another way).
    """
    tags = [int(t) for t in np.atleast_1d(tags)]
    starts = np.asarray(starts, np.int64)
    ends = np.asarray(ends, np.int64)
    n = len(starts)
    nonempty = ends > starts
    empty_result = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.uint8))
    if not nonempty.any():
        return (*empty_result, np.zeros(n, np.int64), np.ones(n, bool))
    lo, hi = int(starts[nonempty].min()), int(ends[nonempty].max())
    total = int((ends - starts)[nonempty].sum())
    if 2 * total > hi - lo:  # runs fill their span (track states): scan it whole
        positions = None
        region = arr[lo:hi]
    else:  # short runs scattered far apart (lane tails among polylines): visit only them
        positions = _span_positions(starts[nonempty], ends[nonempty])
        region = arr[positions]
    is_tag = region == tags[0]
    for tag in tags[1:]:  # comparisons beat a 256-entry lookup table by ~10x here
        is_tag |= region == tag
    cand = lo + np.flatnonzero(is_tag) if positions is None else positions[is_tag]
    owner = np.searchsorted(starts, cand, side="right") - 1
    inside = (owner >= 0) & (cand < ends[np.maximum(owner, 0)])
    cand, owner = cand[inside], owner[inside]
    length = arr[cand + 1].astype(np.int64)
    succ = cand + 2 + length
    run_end = ends[owner]
    # Drop candidates whose successor is neither a tag nor the run's end: every real item
    # passes, and almost every payload byte that merely equals a tag does not.
    at_succ = arr[np.minimum(succ, len(arr) - 1)]
    follows = succ == run_end
    for tag in tags:
        follows |= at_succ == tag
    keep = (length < 0x80) & (succ <= run_end) & follows
    cand, owner, length, succ, run_end = cand[keep], owner[keep], length[keep], succ[keep], run_end[keep]
    fast = _consecutive_chains(arr, cand, owner, length, succ, starts, ends, nonempty)
    if fast is not None:
        return fast
    # Likewise every real item but a run's first is some item's successor; drop candidates no
    # candidate points at (twice: a false one may have pointed at another), and try again.
    for _ in range(2):
        pointed = np.zeros(hi - lo + 1, bool)
        pointed[np.minimum(succ, hi) - lo] = True
        pointed[starts[nonempty] - lo] = True
        keep = pointed[cand - lo]
        if keep.all():
            break
        cand, owner, length, succ, run_end = cand[keep], owner[keep], length[keep], succ[keep], run_end[keep]
    fast = _consecutive_chains(arr, cand, owner, length, succ, starts, ends, nonempty)
    if fast is not None:
        return fast
    terminal = (length >= 0x80) | (succ >= run_end)
    succ_index = np.minimum(np.searchsorted(cand, succ), max(len(cand) - 1, 0))
    linked = ~terminal & (cand[succ_index] == succ) if len(cand) else terminal
    index = np.arange(len(cand))
    jump = np.where(linked, succ_index, index)
    first = np.minimum(np.searchsorted(cand, starts), max(len(cand) - 1, 0))
    starts_ok = nonempty & (len(cand) > 0) & (cand[first] == starts) if len(cand) else np.zeros(n, bool)
    member = np.zeros(len(cand), bool)
    member[first[starts_ok]] = True
    while True:
        grown = member.copy()
        grown[jump[member]] = True
        if np.array_equal(grown, member):
            break
        member = grown
        jump = jump[jump]
    # A good run ends with exactly one reached item that stops the chain, and it stops at the end.
    last = member & ~linked
    clean_end = last & (length < 0x80) & (succ == run_end)
    ok = ~nonempty | (
        starts_ok
        & (np.bincount(owner[last], minlength=n) == 1)
        & (np.bincount(owner[clean_end], minlength=n) == 1)
    )
    keep = member & ok[owner]
    item_start = cand[keep] + 2
    counts = np.bincount(owner[keep], minlength=n)
    return item_start, item_start + length[keep], arr[cand[keep]], counts, ok


def _consecutive_chains(arr, cand, owner, length, succ, starts, ends, nonempty):
    """walk_chains' common case without pointer doubling, or None when it does not apply.

    After filtering, the candidates are usually exactly the items, each run's items
    consecutive; that is checked (first item at the run start, each item's successor the next
    item, the last one ending the run), and any doubt returns None.
    """
    n = len(starts)
    counts = np.bincount(owner, minlength=n)
    first = np.zeros(n, np.int64)
    np.cumsum(counts[:-1], out=first[1:])
    nonzero = counts > 0
    if not np.array_equal(nonzero, nonempty) or not np.all(cand[first[nonzero]] == starts[nonzero]):
        return None
    same_run = owner[1:] == owner[:-1]
    if not np.all(succ[:-1][same_run] == cand[1:][same_run]):
        return None
    if not np.all(succ[first[nonzero] + counts[nonzero] - 1] == ends[nonzero]):
        return None
    item_start = cand + 2
    return item_start, item_start + length, arr[cand], counts, np.ones(n, bool)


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


def decode_varint_messages(arr: np.ndarray, starts: np.ndarray, ends: np.ndarray, schema, trailing_tag=None):
    """Decodes many messages whose leading fields are all varints, in one pass.

    A message of varint fields is itself a run of varints (tag, value, tag, value, ...), so one
    decode_varint_stream call reads them all; the tags are then checked against `schema`.

    Args:
      schema: (name, field_number, kind) of the varint fields, in order; kinds int32, int64, enum.
      trailing_tag: a tag that may follow the schema's fields (a field the caller ignores; any
        bytes after it are ignored too); otherwise the message must end after them.

    Returns:
      (columns, ok): as decode_columns; messages not ok need another decoder.
    """
    n = len(starts)
    k = 2 * len(schema)
    values, counts = decode_varint_stream(arr, starts, ends)
    first = np.zeros(n, np.int64)
    np.cumsum(counts[:-1], out=first[1:])
    ok = counts >= k
    if trailing_tag is None:
        ok &= counts == k
    index = np.minimum(first[:, None] + np.arange(k)[None, :], max(len(values) - 1, 0))
    table = values[index] if len(values) else np.zeros((n, k), np.int64)
    want = np.array([(number << 3) | VARINT for _, number, _ in schema], np.int64)
    ok &= np.all(table[:, 0::2] == want[None, :], axis=1)
    if trailing_tag is not None:
        nxt = values[np.minimum(first + k, max(len(values) - 1, 0))] if len(values) else np.zeros(n, np.int64)
        ok &= (counts == k) | (nxt == trailing_tag)
    columns = {name: table[:, 2 * i + 1].astype(KINDS[kind][1]) for i, (name, _, kind) in enumerate(schema)}
    return columns, ok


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


def _field_sizes_general(arr: np.ndarray, pos: np.ndarray):
    """Field sizes at `pos` read in full; returns (size, one-byte tag or 0, bad)."""
    tag, tag_len = _varints_at(arr, pos)
    tag = tag.astype(np.int64)  # at most 5 bytes when valid: no overflow
    wt = tag & 7
    bad = (tag_len > 5) | ((tag >> 3) == 0) | ((wt != VARINT) & (wt != FIXED64) & (wt != LEN) & (wt != FIXED32))
    size = np.where(wt == FIXED64, 8, 4) + tag_len
    value = pos + tag_len
    for wire_type in (VARINT, LEN):
        rows = np.flatnonzero((wt == wire_type) & ~bad)
        if len(rows):
            length, nbytes = _varints_at(arr, value[rows])
            if wire_type == VARINT:
                size[rows] = tag_len[rows] + nbytes
            else:
                length = np.minimum(length, np.uint64(_BIG)).astype(np.int64)
                size[rows] = tag_len[rows] + nbytes + length
            bad[rows] |= nbytes > 10
    one_byte = np.where(tag_len == 1, tag, 0)
    return size, one_byte, bad


class _RunChains:
    """Every run of `tag` items inside the given spans, found at once.

    Each byte equal to the tag is a candidate item with successor `pos + size`; candidates that
    no candidate points at are dropped (every run item but a run's first is pointed at, and
    almost no payload byte is), then pointer doubling gives each candidate the end of the chain
    of consecutive items it starts. A payload byte that survives may still chain into a real
    run: items are verified when a run is expanded (RunChains.expand).
    """

    def __init__(self, arr: np.ndarray, starts: np.ndarray, ends: np.ndarray, tag: int):
        nonempty = ends > starts
        self.pos = np.zeros(0, np.int64)
        if not nonempty.any():
            return
        lo, hi = int(starts[nonempty].min()), int(ends[nonempty].max())
        total = int((ends - starts)[nonempty].sum())
        if 2 * total > hi - lo:
            cand = lo + np.flatnonzero(arr[lo:hi] == tag)
        else:
            positions = _span_positions(starts[nonempty], ends[nonempty])
            cand = positions[arr[positions] == tag]
        order = np.argsort(starts, kind="stable")
        sorted_starts = starts[order]
        owner = order[np.maximum(np.searchsorted(sorted_starts, cand, side="right") - 1, 0)]
        length, nbytes = _varints_at(arr, cand + 1)
        succ = cand + 1 + nbytes + np.minimum(length, np.uint64(_BIG)).astype(np.int64)
        keep = (cand >= starts[owner]) & (nbytes <= 10) & (succ <= ends[owner])
        cand, owner, succ = cand[keep], owner[keep], succ[keep]
        pointed = np.zeros(hi - lo + 1, bool)
        pointed[succ - lo] = True
        keep = pointed[cand - lo]
        self.pos, self.owner, self.succ = cand[keep], owner[keep], succ[keep]
        m = len(self.pos)
        if m == 0:
            self.last = self.end = np.zeros(0, np.int64)
            return
        nxt = np.arange(1, m + 1)
        nxt_c = np.minimum(nxt, m - 1)
        hit = (nxt < m) & (self.pos[nxt_c] == self.succ) & (self.owner[nxt_c] == self.owner)
        miss = np.flatnonzero(~hit)
        j = np.minimum(np.searchsorted(self.pos, self.succ[miss]), m - 1)
        far = (self.pos[j] == self.succ[miss]) & (self.owner[j] == self.owner[miss])
        ptr = np.where(hit, nxt_c, np.arange(m))
        ptr[miss[far]] = j[far]
        while True:
            jumped = ptr[ptr]
            if np.array_equal(jumped, ptr):
                break
            ptr = jumped
        self.last = ptr
        self.end = self.succ[ptr]

    def find(self, succ: np.ndarray, owner: np.ndarray):
        """For items ending at `succ`: (index of the next item, or -1; end of the run)."""
        m = len(self.pos)
        if m == 0:
            return np.full(len(succ), -1), succ.copy()
        j = np.minimum(np.searchsorted(self.pos, succ), m - 1)
        hit = (self.pos[j] == succ) & (self.owner[j] == owner)
        return np.where(hit, j, -1), np.where(hit, self.end[j], succ)

    def expand(self, first: np.ndarray):
        """Candidate indices of the runs starting at candidates `first` (>= 0), run by run.

        Returns:
          (indices, counts): concatenated item indices and the number of items of each run.
        """
        if len(first) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        stop = np.searchsorted(self.pos, self.end[first])
        counts = stop - first
        ids = _ranges(first, counts)
        run = np.repeat(np.arange(len(first)), counts)
        keep = self.last[ids] == self.last[first[run]]
        if not keep.all():
            ids, run = ids[keep], run[keep]
            counts = np.bincount(run, minlength=len(first))
        # Verify each run is a chain: every item's successor is the next item.
        same = run[1:] == run[:-1]
        broken = same & (self.succ[ids[:-1]] != self.pos[ids[1:]])
        if broken.any():
            parts, new_counts = [], counts.copy()
            bad_runs = set(run[1:][broken].tolist())
            offsets = np.concatenate([[0], np.cumsum(counts)])
            for r in range(len(first)):
                if r not in bad_runs:
                    parts.append(ids[offsets[r]:offsets[r + 1]])
                    continue
                chain, x = [], int(first[r])
                while True:  # a payload byte that chained into the run: follow the real chain
                    chain.append(x)
                    if self.last[x] == x:
                        break
                    x = int(np.searchsorted(self.pos, self.succ[x]))
                parts.append(np.array(chain, np.int64))
                new_counts[r] = len(chain)
            ids, counts = np.concatenate(parts), new_counts
        return ids, counts


def _ranges(first: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Concatenation of arange(first[i], first[i] + counts[i])."""
    offsets = np.zeros(len(first), np.int64)
    np.cumsum(counts[:-1], out=offsets[1:])
    return np.arange(int(counts.sum())) + np.repeat(first - offsets, counts)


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
    rows = np.zeros(256, np.intp)
    for i, tag in enumerate(singular):
        rows[tag] = i + 1
    is_listed = np.zeros(256, bool)
    is_listed[list(listed)] = True
    slots = np.full((len(singular) + 1) * n, -1, np.int64)
    chains = _RunChains(arr, starts, ends, run_tag) if run_tag is not None else None
    u16 = np.ndarray((len(arr) - 1,), "<u2", arr, 0, (1,))
    bad = np.zeros(n, bool)
    idx = np.flatnonzero(ends > starts)
    cur, end = starts[idx], ends[idx]
    found, segments = [], []
    k = 0
    while len(idx):
        key = u16[cur].astype(np.intp)
        size = _FIELD_SIZE[key]
        tag = key & 0xFF
        slow = np.flatnonzero(size >= _BIG)
        if len(slow):
            size[slow], tag[slow], wrong = _field_sizes_general(arr, cur[slow])
            bad[idx[slow[wrong]]] = True
            size[slow[wrong]] = _BIG
        slots[rows[tag] * n + idx] = cur
        if listed:
            pick = np.flatnonzero(is_listed[tag])
            if len(pick):
                found.append((idx[pick], np.full(len(pick), k), cur[pick], tag[pick]))
        if chains is not None:
            pick = np.flatnonzero(tag == run_tag)
            if len(pick):
                succ = cur[pick] + size[pick]
                first, run_end = chains.find(succ, idx[pick])
                size[pick] = run_end - cur[pick]
                segments.append((idx[pick], np.full(len(pick), k), cur[pick], succ, first))
        nxt = cur + size
        over = nxt > end
        if over.any():
            bad[idx[over]] = True
        live = nxt < end
        idx, cur, end = idx[live], nxt[live], end[live]
        k += 1
    last = slots.reshape(len(singular) + 1, n)[1:]
    lists = {}
    if listed:
        parts = [np.concatenate(c) for c in zip(*found)] if found else [np.zeros(0, np.int64)] * 4
        order = np.lexsort((parts[1], parts[0]))
        owner, pos, tags = parts[0][order], parts[2][order], parts[3][order]
        for tag in listed:
            pick = tags == tag
            lists[tag] = (owner[pick], pos[pick])
    run = None
    if chains is not None:
        run = _expand_segments(chains, segments)
    return Scan(last, lists, run, ~bad)


def _expand_segments(chains: _RunChains, segments):
    """(owner, pos) of every run item, in message order, from the runs the lockstep crossed."""
    if not segments:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    owner, k, head, _, first = (np.concatenate(c) for c in zip(*segments))
    order = np.lexsort((k, owner))
    owner, head, first = owner[order], head[order], first[order]
    has_rest = first >= 0
    ids, counts = chains.expand(first[has_rest])
    rest = np.zeros(len(owner), np.int64)
    rest[has_rest] = counts
    # Segment s contributes its head, then its rest items.
    sizes = 1 + rest
    offsets = np.zeros(len(owner), np.int64)
    np.cumsum(sizes[:-1], out=offsets[1:])
    pos = np.zeros(int(sizes.sum()), np.int64)
    pos[offsets] = head
    is_rest = np.ones(len(pos), bool)
    is_rest[offsets] = False
    pos[is_rest] = chains.pos[ids]
    return np.repeat(owner, sizes), pos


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
