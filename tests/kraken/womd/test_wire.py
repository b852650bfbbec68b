"""Bulk wire-format primitives against a plain Python reading of the same bytes."""

from __future__ import annotations

import numpy as np
import pytest

from kraken.womd import wire

SCHEMA = (("a", 1, "double"), ("b", 2, "float"), ("c", 3, "int64"), ("d", 4, "int32"), ("e", 5, "bool"))


def _python_decode(buf: bytes, a: int, b: int) -> dict:
    out = {name: 0 for name, _, _ in SCHEMA}
    by_number = {number: (name, kind) for name, number, kind in SCHEMA}
    for number, wt, va, vb in wire.fields(buf, a, b):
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
    arr = wire.as_padded_array(buf)
    got, ok = wire.decode_columns(arr, offsets[:-1], offsets[1:], SCHEMA)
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
            value = {wire.VARINT: wire.encode_varint(int(rng.integers(0, 1 << 62))), wire.FIXED64: rng.bytes(8),
                     wire.FIXED32: rng.bytes(4), wire.LEN: rng.bytes(int(rng.integers(0, 200)))}[wt]
            groups.append([_field(number, wt, value)])
        if rng.random() < 0.3:  # a known field number with another wire type is an unknown field
            groups.append([_field(1, wire.VARINT, b"\x05")])
        messages.append(_interleave(groups, rng) if rng.random() < 0.7 else b"".join(b"".join(g) for g in groups))
        expected.append(want)
    data = b"".join(messages)
    starts = np.cumsum([0] + [len(m) for m in messages[:-1]]).astype(np.int64)
    ends = starts + np.array([len(m) for m in messages], np.int64)
    got, ok = wire.decode_columns(wire.as_padded_array(data), starts, ends, SCHEMA)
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
    got, ok = wire.decode_columns(wire.as_padded_array(buf), starts, ends, (("x", 1, "int64"), ("y", 2, "int64")))
    assert ok.tolist() == [True, False, False, True]
    assert got["x"][0] == 7 and got["y"][0] == 5 and got["x"][3] == 0


@pytest.mark.parametrize("seed", range(4))
def test_scan_messages_crosses_runs_whatever_their_sizes_and_neighbours(seed):
    """Runs of one repeated message field broken by other fields, payloads full of tag bytes,
    items of many sizes: every item is found, in order, and nothing else."""
    rng = np.random.default_rng(seed)
    tag = 0x1A
    messages, expected = [], []
    for _ in range(int(rng.integers(1, 120))):
        fields, items = [], []
        for _ in range(int(rng.integers(0, 300))):
            r = rng.random()
            if r < 0.85:
                size = int(rng.choice([3, 27, 27, 27, 59, 200]))
                payload = rng.choice([tag, 0x0B, 0x3B, 7, 0x80, 27], size=size).astype(np.uint8).tobytes()
                fields.append(_field(3, wire.LEN, payload))
                items.append(payload)
            elif r < 0.95:
                fields.append(_field(1, wire.VARINT, wire.encode_varint(int(rng.integers(0, 1 << 20)))))
            else:
                fields.append(_field(int(rng.choice([2, 16, 4000])), wire.FIXED64, rng.bytes(8)))
        messages.append(b"".join(fields))
        expected.append(items)
    data = b"".join(messages)
    starts = np.cumsum([0] + [len(m) for m in messages[:-1]]).astype(np.int64)
    ends = starts + np.array([len(m) for m in messages], np.int64)
    arr = wire.as_padded_array(data)
    scan = wire.scan_messages(arr, starts, ends, singular=(0x08,), run_tag=tag)
    assert scan.ok.all()
    owner, pos = scan.run
    a, b = wire.len_spans(arr, pos)
    got = [[] for _ in messages]
    for o, x, y in zip(owner.tolist(), a.tolist(), b.tolist()):
        got[o].append(data[x:y])
    assert got == expected


@pytest.mark.parametrize("seed", range(4))
def test_chain_items_finds_pure_runs_or_declines(seed):
    """Spans that are only `tag len payload` items (payloads full of tag bytes) give every item
    in order; a span with anything else in it makes chain_items decline, never guess."""
    rng = np.random.default_rng(seed)
    tag = 0x1A
    spans, expected = [], []
    for _ in range(int(rng.integers(1, 60))):
        items = []
        for _ in range(int(rng.integers(0, 100))):
            size = int(rng.choice([0, 3, 11, 59, 59, 59, 127]))
            items.append(rng.choice([tag, 0x0B, 0x3B, 7, 2, 59, 0x80], size=size).astype(np.uint8).tobytes())
        spans.append(items)
    intruder = int(rng.integers(0, len(spans))) if seed % 2 else None
    messages, want = [], []
    for i, items in enumerate(spans):
        fields = [_field(3, wire.LEN, p) for p in items]
        if i == intruder:  # another field, or an item too long for a one-byte length
            extra = _field(1, wire.VARINT, b"\x05") if seed % 4 == 1 else _field(3, wire.LEN, bytes(200))
            fields.insert(int(rng.integers(0, len(fields) + 1)), extra)
        messages.append(b"".join(fields))
        want.append(items)
    data = b"".join(messages)
    starts = np.cumsum([0] + [len(m) for m in messages[:-1]]).astype(np.int64)
    ends = starts + np.array([len(m) for m in messages], np.int64)
    arr = wire.as_padded_array(data)
    found = wire.chain_items(arr, starts, ends, tag)
    if intruder is not None:
        assert found is None
        return
    assert found is not None
    owner, pos = found
    a, b = wire.len_spans(arr, pos)
    got = [[] for _ in messages]
    for o, x, y in zip(owner.tolist(), a.tolist(), b.tolist()):
        got[o].append(data[x:y])
    assert got == want


@pytest.mark.parametrize("values", [[0, 1, 127, 128, 300, 2**31, 2**63 - 1, -1, -(2**40)], []])
def test_varint_stream_round_trip(values):
    spans = [b"".join(wire.encode_varint(v) for v in values), b"", wire.encode_varint(5)]
    buf = b"".join(spans)
    starts = np.cumsum([0] + [len(x) for x in spans[:-1]])
    ends = starts + [len(x) for x in spans]
    got, counts = wire.decode_varint_stream(wire.as_padded_array(buf), starts, ends)
    assert counts.tolist() == [len(values), 0, 1]
    assert got.tolist() == values + [5]


def test_truncated_fields_raise_wire_errors():
    with pytest.raises(wire.WireError, match="past its message"):
        list(wire.fields(b"\x0a\x05ab", 0, 4))
    with pytest.raises(wire.WireError, match="varint"):
        list(wire.fields(b"\x08\xff\xff", 0, 3))
    with pytest.raises(wire.WireError, match="wire type"):
        list(wire.fields(b"\x0b", 0, 1))
