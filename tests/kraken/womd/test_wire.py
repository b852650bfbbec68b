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
