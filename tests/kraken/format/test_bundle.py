"""KTB1 bundles: every listed dtype round-trips; anything else is refused without unpickling."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from kraken.errors import FormatError
from kraken.format.bundle import DTYPES, MAGIC, decode_bundle, encode_bundle


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shuffle", [False, True])
def test_every_dtype_round_trips(dtype, shuffle):
    rng = np.random.default_rng(0)
    raw = rng.integers(0, 256, size=3 * 4 * np.dtype(dtype).itemsize, dtype=np.uint8)
    array = raw.view(dtype).reshape(3, 4) if dtype != "|b1" else (raw[:12] % 2).astype(bool).reshape(3, 4)
    out = decode_bundle(
        encode_bundle({"a": array, "empty": np.zeros((0, 5), dtype)}, shuffle=("a",) if shuffle else ())
    )
    assert out["a"].dtype == np.dtype(dtype) and out["a"].shape == (3, 4)
    assert out["a"].tobytes() == array.tobytes()
    assert out["empty"].shape == (0, 5)


def test_big_endian_input_is_stored_little_endian():
    array = np.arange(5, dtype=">i4")
    out = decode_bundle(encode_bundle({"a": array}))["a"]
    assert out.dtype.str == "<i4" and out.tolist() == [0, 1, 2, 3, 4]


def _with_header(header: dict, body: bytes = b"") -> bytes:
    import zstandard

    head = json.dumps(header).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + zstandard.ZstdCompressor().compress(body)


def test_object_and_unknown_dtypes_are_refused():
    with pytest.raises(FormatError, match="dtype"):
        encode_bundle({"a": np.array([object()], dtype=object)})
    with pytest.raises(FormatError, match="'\\|O'"):
        decode_bundle(_with_header({"arrays": [{"name": "a", "dtype": "|O", "shape": [1]}]}, b"\0" * 8))


@pytest.mark.parametrize(
    "data, message",
    [
        (b"PK\x03\x04 a zip file", "not a KTB1 bundle"),
        (MAGIC + b"\xff\x00\x00\x00{", "unreadable KTB1 header"),
        (_with_header({"arrays": [{"name": "a", "dtype": "<f4", "shape": [4]}]}, b"\0" * 8), "header describes 16"),
        (_with_header({"arrays": [{"name": "a", "dtype": "<f4", "shape": [2]}]}, b"\0" * 8)[:-3], "corrupt zstd"),
    ],
)
def test_broken_bundles_are_refused_with_the_reason(data, message):
    with pytest.raises(FormatError, match=message) as info:
        decode_bundle(data, where="shard-000001.tar:abc.agents.ktb")
    assert "shard-000001.tar:abc.agents.ktb" in str(info.value)
