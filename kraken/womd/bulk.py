"""Many protobuf messages of one type read at once: one compiled walk over their fields.

WOMD scenarios hold ~7.5k ObjectState and ~20k MapPoint messages. Reading them through the
protobuf runtime's per-field Python attributes costs ~18 ms per scene; numpy can read them in
bulk only while their byte layout is known in advance (field order, sizes), and a valid
encoding may put fields in any order, repeat or omit them, or add unknown ones. So the walk
over the fields is compiled with numba: one pass, any layout, the same cost for all.

What a walk keeps (scan_messages): for each wanted singular tag, its last occurrence in each
message (last wins, as protobuf has it); for each listed tag, every occurrence in order. A tag
is number << 3 | wire type, so a known field number with another wire type is an unknown
field, as the official parser treats it; unknown fields are skipped by their wire type.
Messages that are not a valid field sequence (overruns, bad varints, groups, field 0) are
flagged, for the pure-Python reader (kraken.womd.wire.fields) to name the fault.

numba compiles the walk on its first call in a process (a few seconds) and caches the machine
code beside this file (`cache=True`): later processes load it in well under a second.
"""

from __future__ import annotations

import numba
import numpy as np

from kraken.womd.wire import KINDS, LEN

__all__ = ["Items", "Scan", "scan_messages", "decode_columns", "as_kind"]


@numba.njit(cache=True, nogil=True)
def _varint(buf, p, end):
    """(value, position after it) of the varint at p; position -1 when it is cut or overlong."""
    value = np.uint64(0)
    for k in range(10):
        if p + k >= end:
            return value, -1
        b = buf[p + k]
        value |= np.uint64(b & 0x7F) << np.uint64(7 * k)
        if b < 0x80:
            return value, p + k + 1
    return value, -1


@numba.njit(cache=True, nogil=True)
def _little_endian(buf, p, size):
    value = np.uint64(0)
    for k in range(size):
        value |= np.uint64(buf[p + k]) << np.uint64(8 * k)
    return value


@numba.njit(cache=True, nogil=True)
def _walk(buf, starts, ends, role, singular, listed, has_len):
    """Walks every message's fields.

    Args:
      buf: the bytes (uint8).
      role: for each one-byte tag, -1 skip, r >= 0 singular row r, -2 - k listed tag k.
      singular, listed: how many of each; has_len: whether a singular tag is LEN.

    Returns:
      (ok, at, value, stop, counts, items): ok per message; at/value/stop (singular, n) the
      last occurrence's field start (-1 absent), raw value and end (rows only when has_len);
      counts (listed,) and items (3, total) owner/value/end of the listed fields, grouped by
      listed tag, in message order within each group.
    """
    n = len(starts)
    ok = np.ones(n, np.bool_)
    at = np.full((singular, n), -1, np.int64)
    value = np.zeros((singular, n), np.int64)
    stop = np.zeros((singular if has_len else 0, n), np.int64)
    # owner, listed index, value, end of each listed field; a field takes at least 2 bytes
    bound = 0
    if listed:
        for i in range(n):
            bound += max(min(ends[i], len(buf)) - max(starts[i], 0), 0) // 2
    found = np.empty((bound, 4), np.int64)
    m = 0
    for i in range(n):
        p = max(starts[i], 0)
        end = min(ends[i], len(buf))
        while p < end:
            start = p
            tag = np.int64(buf[p])
            if tag < 0x80:
                p += 1
            else:
                t, p = _varint(buf, p, end)
                if p < 0 or t >= np.uint64(1 << 32):
                    ok[i] = False
                    break
                tag = np.int64(t)
            wire_type = tag & 7
            if tag >> 3 == 0:
                ok[i] = False
                break
            if wire_type == 0:
                raw, p = _varint(buf, p, end)
                if p < 0:
                    ok[i] = False
                    break
                v = np.int64(raw)
            elif wire_type == 1 or wire_type == 5:  # fixed64, fixed32
                width = 8 if wire_type == 1 else 4
                if p + width > end:
                    ok[i] = False
                    break
                v = np.int64(_little_endian(buf, p, width))
                p += width
            elif wire_type == 2:
                length, v = _varint(buf, p, end)
                if v < 0 or length > np.uint64(end - v):
                    ok[i] = False
                    break
                p = v + np.int64(length)
            else:  # groups (3, 4) and the undefined 6, 7
                ok[i] = False
                break
            if tag >= 0x80:
                continue
            r = role[tag]
            if r >= 0:
                at[r, i] = start
                value[r, i] = v
                if wire_type == 2:
                    stop[r, i] = p
            elif r <= -2:
                found[m, 0] = i
                found[m, 1] = -2 - r
                found[m, 2] = v
                found[m, 3] = p
                m += 1
    counts = np.zeros(listed, np.int64)
    for j in range(m):
        counts[found[j, 1]] += 1
    cursor = np.zeros(listed, np.int64)
    for k in range(1, listed):
        cursor[k] = cursor[k - 1] + counts[k - 1]
    items = np.empty((3, m), np.int64)
    for j in range(m):
        k = found[j, 1]
        items[0, cursor[k]] = found[j, 0]
        items[1, cursor[k]] = found[j, 2]
        items[2, cursor[k]] = found[j, 3]
        cursor[k] += 1
    return ok, at, value, stop, counts, items


class Items:
    """Every occurrence of one listed tag, in message order: `owner` (the message's row),
    `value` (a varint's value, fixed bits, or a LEN field's payload start) and `stop` (the end
    of the field: a LEN payload's end), all int64 (k,)."""

    def __init__(self, owner, value, stop):
        self.owner, self.value, self.stop = owner, value, stop

    def __len__(self) -> int:
        return len(self.owner)


class Scan:
    """What scan_messages found in n messages.

    Attributes:
      at: (len(singular), n) int64 field start of each singular tag's last occurrence, -1 absent.
      value: (len(singular), n) int64 raw value of that occurrence (0 absent): a varint's 64
        bits, a fixed field's bits, a LEN field's payload start.
      stop: (len(singular), n) int64 end of that occurrence (a LEN payload's end); (0, n) when
        no singular tag is LEN.
      listed: tag -> Items of every occurrence of that listed tag.
      ok: (n,) bool, messages that are a valid field sequence to their end.
    """

    def __init__(self, at, value, stop, listed, ok):
        self.at, self.value, self.stop, self.listed, self.ok = at, value, stop, listed, ok


def scan_messages(arr: np.ndarray, starts, ends, singular=(), listed=()) -> Scan:
    """Walks the fields of many messages of one type, in any order.

    Args:
      arr: the buffer as uint8 (np.frombuffer of the record).
      starts, ends: payload spans of the messages.
      singular: one-byte tags whose last occurrence is wanted.
      listed: one-byte tags of which every occurrence is wanted.
    """
    starts = np.ascontiguousarray(starts, np.int64)
    ends = np.ascontiguousarray(ends, np.int64)
    role = np.full(128, -1, np.int64)
    for k, tag in enumerate(listed):
        role[tag] = -2 - k
    for row, tag in enumerate(singular):
        role[tag] = row
    has_len = any(tag & 7 == LEN for tag in singular)
    ok, at, value, stop, counts, items = _walk(arr, starts, ends, role, len(singular), len(listed), has_len)
    found, first = {}, 0
    for tag, count in zip(listed, counts.tolist()):
        found[tag] = Items(*items[:, first : first + count])
        first += count
    return Scan(at, value, stop, found, ok)


def as_kind(raw: np.ndarray, kind: str) -> np.ndarray:
    """Raw values (Scan.value rows, Items.value) as the dtype of a KINDS kind."""
    if kind == "double":
        return np.ascontiguousarray(raw).view(np.float64)
    if kind == "float":
        return raw.astype(np.uint32).view(np.float32)
    if kind == "bool":
        return raw != 0
    return raw.astype(KINDS[kind][1])  # int32, enum: the low bits, as protobuf reads them


def decode_columns(arr: np.ndarray, starts, ends, schema):
    """Decodes many messages of one type at once, one column per field.

    Args:
      arr: the buffer as uint8.
      starts, ends: int64 (n,) payload spans of the messages.
      schema: sequence of (name, field_number, kind); kind is a key of KINDS, field numbers < 16.

    Returns:
      (columns, ok): columns maps name to an (n,) array with the proto default where the field is
      absent (for "message", the (n, 2) payload span, (-1, -1) when absent); ok is a bool (n,)
      mask of messages that are well-formed (the others need an exact error from elsewhere).
    """
    tags = [(number << 3) | KINDS[kind][0] for _, number, kind in schema]
    scan = scan_messages(arr, starts, ends, singular=tags)
    columns = {}
    for row, (name, _, kind) in enumerate(schema):
        if KINDS[kind][0] == LEN:
            span = np.stack([scan.value[row], scan.stop[row]], axis=-1)
            span[scan.at[row] < 0] = -1
            columns[name] = span
        else:
            columns[name] = as_kind(scan.value[row], kind)
    return columns, scan.ok
