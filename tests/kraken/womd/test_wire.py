"""Wire-format primitives of kraken.womd.wire."""

from __future__ import annotations

import numpy as np
import pytest

from kraken.womd import wire


@pytest.mark.parametrize("values", [[0, 1, 127, 128, 300, 2**31, 2**63 - 1, -1, -(2**40)], []])
def test_varint_stream_round_trip(values):
    spans = [b"".join(wire.encode_varint(v) for v in values), b"", wire.encode_varint(5)]
    buf = b"".join(spans)
    starts = np.cumsum([0] + [len(x) for x in spans[:-1]])
    ends = starts + [len(x) for x in spans]
    got, counts = wire.decode_varint_stream(np.frombuffer(buf, np.uint8), starts, ends)
    assert counts.tolist() == [len(values), 0, 1]
    assert got.tolist() == values + [5]


def test_truncated_fields_raise_wire_errors():
    with pytest.raises(wire.WireError, match="past its message"):
        list(wire.fields(b"\x0a\x05ab", 0, 4))
    with pytest.raises(wire.WireError, match="varint"):
        list(wire.fields(b"\x08\xff\xff", 0, 3))
    with pytest.raises(wire.WireError, match="wire type"):
        list(wire.fields(b"\x0b", 0, 1))


def test_field_writers_read_back():
    values = [0, 1, 300, 2**40, -1]
    msg = wire.varint_field(3, 7) + wire.len_field(2, wire.encode_packed_varints(values)) + wire.len_field(20, b"xy")
    got = list(wire.fields(msg, 0, len(msg)))
    assert [(n, t) for n, t, _, _ in got] == [(3, wire.VARINT), (2, wire.LEN), (20, wire.LEN)]
    assert wire.read_varint(msg, got[0][2], got[0][3])[0] == 7
    _, _, a, b = got[1]
    decoded, counts = wire.decode_varint_stream(np.frombuffer(msg, np.uint8), np.array([a]), np.array([b]))
    assert decoded.tolist() == values and counts.tolist() == [len(values)]
    assert msg[got[2][2] : got[2][3]] == b"xy"
    assert wire.encode_packed_varints(np.zeros(0, np.int64)) == b""


def test_varint_stream_rejects_overlong_and_cut_runs():
    with pytest.raises(wire.WireError, match="overlong"):
        wire.decode_varint_stream(np.frombuffer(b"\xff" * 11 + b"\x01", np.uint8), np.array([0]), np.array([12]))
    with pytest.raises(wire.WireError, match="cut short"):
        wire.decode_varint_stream(np.frombuffer(b"\x01\x80", np.uint8), np.array([0]), np.array([2]))
