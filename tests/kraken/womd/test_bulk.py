"""The compiled bulk walk (kraken.womd.bulk) against a plain Python reading of the same bytes."""

from __future__ import annotations

import numpy as np
import pytest

from kraken.womd import bulk, wire

SCHEMA = (("a", 1, "double"), ("b", 2, "float"), ("c", 3, "int64"), ("d", 4, "int32"), ("e", 5, "bool"))


def _python_decode(buf: bytes, a: int, b: int) -> dict:
    out = {name: 0 for name, _, _ in SCHEMA}
    by_number = {number: (name, kind) for name, number, kind in SCHEMA}
    for number, _, va, vb in wire.fields(buf, a, b):
        name, kind = by_number[number]
        if kind == "double":
            out[name] = np.frombuffer(buf[va:vb], "<f8")[0]
        elif kind == "float":
            out[name] = np.frombuffer(buf[va:vb], "<f4")[0]
        else:
            value, _ = wire.read_varint(buf, va, vb)
            out[name] = value - (1 << 64) if value >> 63 else value
    return out


def _random_messages(rng, n):
    cols = {
        "a": rng.normal(size=n) * 1e4,
        "b": rng.normal(size=n).astype(np.float32),
        "c": rng.integers(-(1 << 40), 1 << 40, n),
        "d": rng.integers(-1000, 300, n).astype(np.int32),
        "e": rng.random(n) < 0.5,
    }
    present = {name: rng.random(n) < 0.8 for name in cols}
    data, offsets = wire.encode_columns(cols, SCHEMA, present)
    return data.tobytes(), offsets, cols, present


@pytest.mark.parametrize("n", [5, 500])
def test_decode_columns_matches_python(n):
    rng = np.random.default_rng(n)
    buf, offsets, cols, present = _random_messages(rng, n)
    arr = np.frombuffer(buf, np.uint8)
    got, ok = bulk.decode_columns(arr, offsets[:-1], offsets[1:], SCHEMA)
    assert ok.all()
    for i in range(n):
        want = _python_decode(buf, int(offsets[i]), int(offsets[i + 1]))
        for name, _, _ in SCHEMA:
            assert got[name][i] == want[name], (i, name)
            expected = cols[name][i] if present[name][i] else 0
            assert got[name][i] == expected, (i, name)


def _field(number: int, wire_type: int, value: bytes) -> bytes:
    if wire_type == wire.LEN:
        value = wire.encode_varint(len(value)) + value
    return wire.encode_varint((number << 3) | wire_type) + value


def _interleave(groups: list[list[bytes]], rng) -> bytes:
    """A random interleaving of the groups; each group's fields keep their order."""
    order = rng.permutation(np.repeat(np.arange(len(groups)), [len(g) for g in groups]))
    taken = [0] * len(groups)
    out = []
    for g in order.tolist():
        out.append(groups[g][taken[g]])
        taken[g] += 1
    return b"".join(out)


@pytest.mark.parametrize("seed", range(6))
def test_decode_columns_reads_any_order_repeats_and_unknown_fields(seed):
    """Random field orders, repeated singular fields (last wins), unknown fields of every wire
    type and tag size, empty messages: decode_columns agrees with a plain Python reading."""
    rng = np.random.default_rng(seed)
    n = int(rng.choice([3, 40, 300]))
    buf, offsets, cols, present = _random_messages(rng, n)
    messages, expected = [], []
    for i in range(n):
        groups, want = [], {}
        for number, wt, va, vb in wire.fields(buf, int(offsets[i]), int(offsets[i + 1])):
            group = [_field(number, wt, buf[va:vb])]
            if rng.random() < 0.2:  # an earlier occurrence with another value: the last one wins
                decoy = wire.encode_varint(int(rng.integers(0, 1 << 40))) if wt == wire.VARINT else rng.bytes(vb - va)
                group.insert(0, _field(number, wt, decoy))
            groups.append(group)
            want[number] = buf[va:vb]
        for _ in range(int(rng.integers(0, 3))):
            number = int(rng.choice([6, 15, 16, 300, 70000, (1 << 29) - 1]))
            wt = int(rng.choice([wire.VARINT, wire.FIXED64, wire.LEN, wire.FIXED32]))
            value = {
                wire.VARINT: wire.encode_varint(int(rng.integers(0, 1 << 62))),
                wire.FIXED64: rng.bytes(8),
                wire.FIXED32: rng.bytes(4),
                wire.LEN: rng.bytes(int(rng.integers(0, 200))),
            }[wt]
            groups.append([_field(number, wt, value)])
        if rng.random() < 0.3:  # a known field number with another wire type is an unknown field
            groups.append([_field(1, wire.VARINT, b"\x05")])
        messages.append(_interleave(groups, rng) if rng.random() < 0.7 else b"".join(b"".join(g) for g in groups))
        expected.append(want)
    data = b"".join(messages)
    starts = np.cumsum([0] + [len(m) for m in messages[:-1]]).astype(np.int64)
    ends = starts + np.array([len(m) for m in messages], np.int64)
    got, ok = bulk.decode_columns(np.frombuffer(data, np.uint8), starts, ends, SCHEMA)
    assert ok.all()
    for i in range(n):
        for name, number, kind in SCHEMA:
            raw = expected[i].get(number)
            if raw is None:
                assert got[name][i] == 0, (i, name)
            elif kind in ("double", "float"):
                assert got[name][i] == np.frombuffer(raw, "<f8" if kind == "double" else "<f4")[0], (i, name)
            else:
                value, _ = wire.read_varint(raw, 0, len(raw))
                value = value - (1 << 64) if value >> 63 else value
                assert got[name][i] == np.array(value).astype(np.int64).astype(wire.KINDS[kind][1]), (i, name)


def test_decode_columns_flags_malformed_messages_only():
    good = b"\x10\x05\x08\x07"  # field 2 then field 1
    overrun = b"\x0a\x09ab"  # a LEN field running past its message
    group = b"\x0b\x0c"  # wire types 3, 4
    buf = good + overrun + group
    starts = np.array([0, 4, 8, 10])
    ends = np.array([4, 8, 10, 10])
    got, ok = bulk.decode_columns(np.frombuffer(buf, np.uint8), starts, ends, (("x", 1, "int64"), ("y", 2, "int64")))
    assert ok.tolist() == [True, False, False, True]
    assert got["x"][0] == 7 and got["y"][0] == 5 and got["x"][3] == 0


@pytest.mark.parametrize("seed", range(4))
def test_scan_messages_lists_every_occurrence_among_any_neighbours(seed):
    """Runs of one repeated message field broken by other fields, payloads full of tag bytes,
    items of many sizes, multi-byte lengths: every item is found, in order, and nothing else;
    the singular field's last occurrence wins."""
    rng = np.random.default_rng(seed)
    tag = 0x1A
    messages, expected, last = [], [], []
    for _ in range(int(rng.integers(1, 120))):
        fields, items, value = [], [], 0
        for _ in range(int(rng.integers(0, 300))):
            r = rng.random()
            if r < 0.85:
                size = int(rng.choice([0, 3, 27, 27, 27, 59, 200]))
                payload = rng.choice([tag, 0x0B, 0x3B, 7, 0x80, 27], size=size).astype(np.uint8).tobytes()
                fields.append(_field(3, wire.LEN, payload))
                items.append(payload)
            elif r < 0.95:
                value = int(rng.integers(0, 1 << 20))
                fields.append(_field(1, wire.VARINT, wire.encode_varint(value)))
            else:
                fields.append(_field(int(rng.choice([2, 16, 4000])), wire.FIXED64, rng.bytes(8)))
        messages.append(b"".join(fields))
        expected.append(items)
        last.append(value)
    data = b"".join(messages)
    starts = np.cumsum([0] + [len(m) for m in messages[:-1]]).astype(np.int64)
    ends = starts + np.array([len(m) for m in messages], np.int64)
    scan = bulk.scan_messages(np.frombuffer(data, np.uint8), starts, ends, singular=(0x08,), listed=(tag,))
    assert scan.ok.all()
    assert scan.value[0].tolist() == last
    items = scan.listed[tag]
    got = [[] for _ in messages]
    for o, x, y in zip(items.owner.tolist(), items.value.tolist(), items.stop.tolist()):
        got[o].append(data[x:y])
    assert got == expected


def test_scan_messages_keeps_field_starts_and_spans_of_singular_messages():
    """A singular LEN field given twice: the last occurrence's field start and payload span."""
    data = _field(2, wire.LEN, b"first") + _field(1, wire.VARINT, b"\x01") + _field(2, wire.LEN, b"second")
    scan = bulk.scan_messages(np.frombuffer(data, np.uint8), [0, 0], [len(data), 0], singular=(0x12, 0x08))
    start = len(data) - len(b"second") - 2
    assert scan.at[:, 0].tolist() == [start, 7] and scan.at[:, 1].tolist() == [-1, -1]
    assert data[scan.value[0, 0] : scan.stop[0, 0]] == b"second" and scan.ok.all()


def _python_walk(buf: bytes, a: int, b: int, singular, listed):
    """(ok, {tag: last field start}, {tag: [(value start, end)]}) by the plain field reader."""
    last, found = {}, {tag: [] for tag in listed}
    try:
        pos = a
        while pos < b:
            start = pos
            number, wt, va, vb, pos = wire.next_field(buf, pos, b)
            tag = (number << 3) | wt
            if tag in singular:
                last[tag] = start
            elif tag in found:
                found[tag].append((va, vb))
    except wire.WireError:
        return False, None, None
    return True, last, found


@pytest.mark.parametrize("seed", range(6))
def test_scan_messages_flags_exactly_what_the_field_reader_rejects(seed):
    """Messages of valid fields with bytes flipped, cut or inserted (spans left as they were):
    a message is flagged exactly when the plain reader raises; the others agree field for field."""
    rng = np.random.default_rng(seed)
    singular, listed = (0x08, 0x11, 0x1D), (0x22, 0x28)
    messages = []
    for _ in range(200):
        fields = []
        for _ in range(int(rng.integers(0, 12))):
            number = int(rng.choice([1, 2, 3, 4, 5, 6, 17, 3000]))
            wt = int(rng.choice([wire.VARINT, wire.FIXED64, wire.LEN, wire.FIXED32]))
            value = {
                wire.VARINT: wire.encode_varint(int(rng.integers(-(1 << 62), 1 << 62))),
                wire.FIXED64: rng.bytes(8),
                wire.FIXED32: rng.bytes(4),
                wire.LEN: rng.bytes(int(rng.integers(0, 150))),
            }[wt]
            fields.append(_field(number, wt, value))
        message = bytearray(b"".join(fields))
        if message and rng.random() < 0.6:
            for _ in range(int(rng.integers(1, 4))):
                where = int(rng.integers(0, len(message)))
                action = rng.integers(0, 3)
                if action == 0:
                    message[where] = int(rng.choice([0x80, 0xFF, 0x0B, 0x0F, 0x00, int(rng.integers(0, 256))]))
                elif action == 1:
                    del message[where : where + int(rng.integers(1, 10))]
                else:
                    message[where:where] = rng.bytes(int(rng.integers(1, 6)))
        messages.append(bytes(message))
    data = b"".join(messages)
    starts = np.cumsum([0] + [len(m) for m in messages[:-1]]).astype(np.int64)
    ends = starts + np.array([len(m) for m in messages], np.int64)
    scan = bulk.scan_messages(np.frombuffer(data, np.uint8), starts, ends, singular=singular, listed=listed)
    got = {tag: [[] for _ in messages] for tag in listed}
    for tag in listed:
        items = scan.listed[tag]
        for o, x, y in zip(items.owner.tolist(), items.value.tolist(), items.stop.tolist()):
            got[tag][o].append((x, y))
    assert 20 < int((~scan.ok).sum()) < 180  # both kinds are there to compare
    for i in range(len(messages)):
        ok, last, found = _python_walk(data, int(starts[i]), int(ends[i]), singular, listed)
        assert bool(scan.ok[i]) == ok, i
        if ok:
            assert {tag: int(scan.at[r, i]) for r, tag in enumerate(singular) if scan.at[r, i] >= 0} == last, i
            for tag in listed:
                want = [(va, vb) for va, vb in found[tag]]
                if tag & 7 == wire.VARINT:  # items give a varint's value; compare the ends
                    assert [y for _, y in got[tag][i]] == [vb for _, vb in want], i
                else:
                    assert got[tag][i] == want, i
