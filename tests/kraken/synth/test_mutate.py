"""Record and framing mutators: deterministic per seed, always a change, and the change they name."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from kraken.synth.mutate import (
    EXTREME_VARINTS,
    FRAMING_MUTATORS,
    MUTATORS,
    PACKED_CLAIM,
    mutant_at,
    mutants,
    mutate,
)
from kraken.synth.tf_example import tf_example_bytes_from_scene
from kraken.womd import wire
from kraken.womd.encode import scenario_bytes_from_scene
from kraken.womd.tfrecord import read_records, record_frame, write_records
from tests.helpers import make_scene, replace

SCENE = make_scene()
RECORDS = {
    "scenario": scenario_bytes_from_scene(SCENE),
    "tf_example": tf_example_bytes_from_scene(SCENE),
}
DONORS = {
    "scenario": scenario_bytes_from_scene(replace(SCENE, scenario_id="donor00000000000")),
    "tf_example": tf_example_bytes_from_scene(replace(SCENE, scenario_id="donor00000000000")),
}


def _largest_claim(data: bytes, start: int, end: int, depth: int = 0) -> int:
    """The largest length a LEN field claims anywhere in data[start:end], reading LEN payloads
    as messages where they parse (no schema), down to where a length runs past its message."""
    largest, pos = 0, start
    while pos < end:
        try:
            tag, pos = wire.read_varint(data, pos, end)
            wire_type = tag & 7
            if wire_type == wire.LEN:
                length, pos = wire.read_varint(data, pos, end)
                if pos + length > end:
                    return max(largest, length)
                if depth < 8:
                    largest = max(largest, _largest_claim(data, pos, pos + length, depth + 1))
                pos += length
            elif wire_type == wire.VARINT:
                pos = wire.read_varint(data, pos, end)[1]
            elif wire_type in (wire.FIXED64, wire.FIXED32):
                pos += 8 if wire_type == wire.FIXED64 else 4
            else:
                return largest
        except wire.WireError:
            return largest
    return largest


@pytest.mark.parametrize("fmt", sorted(RECORDS))
@pytest.mark.parametrize("name", sorted(MUTATORS))
def test_each_mutator_is_deterministic_per_seed_and_changes_the_bytes(name, fmt):
    data, donor = RECORDS[fmt], DONORS[fmt]
    results = [mutate(name, data, np.random.default_rng(seed), donor) for seed in range(6)]
    again = [mutate(name, data, np.random.default_rng(seed), donor) for seed in range(6)]
    assert results == again
    assert all(r != data for r in results)
    assert len(set(results)) > 1


def test_a_campaign_is_the_same_for_a_seed_and_any_mutant_can_be_made_alone():
    records = list(RECORDS.values())
    first = list(mutants(records, seed=3, count=25))
    assert first == list(mutants(records, seed=3, count=25))
    assert first != list(mutants(records, seed=4, count=25))
    assert [name for name, _ in first[: len(MUTATORS)]] == list(MUTATORS)  # the mutators take turns
    name, _, data = mutant_at(records, 3, 17)
    assert (name, data) == first[17]


@pytest.mark.parametrize("fmt", sorted(RECORDS))
def test_length_prefix_claims_at_least_two_gigabytes(fmt):
    data = RECORDS[fmt]
    assert _largest_claim(data, 0, len(data)) < 2**31
    for seed in range(10):
        mutated = mutate("length_prefix", data, np.random.default_rng(seed))
        assert _largest_claim(mutated, 0, len(mutated)) >= 2**31, seed


@pytest.mark.parametrize("fmt", sorted(RECORDS))
def test_packed_count_claims_two_to_the_31_elements(fmt):
    data = RECORDS[fmt]
    for seed in range(10):
        mutated = mutate("packed_count", data, np.random.default_rng(seed))
        assert _largest_claim(mutated, 0, len(mutated)) >= PACKED_CLAIM, seed


def test_varint_extreme_writes_an_extreme_varint():
    data = RECORDS["scenario"]
    extremes = [wire.encode_varint(v) for v in EXTREME_VARINTS]
    for seed in range(10):
        mutated = mutate("varint_extreme", data, np.random.default_rng(seed))
        assert any(mutated.count(e) > data.count(e) for e in extremes), seed


def test_field_shuffle_moves_bytes_without_adding_any():
    data = RECORDS["scenario"]
    for seed in range(5):
        mutated = mutate("field_shuffle", data, np.random.default_rng(seed))
        assert sorted(mutated) == sorted(data)


def test_content_mutants_are_framed_with_valid_crcs(tmp_path):
    path = tmp_path / "mutants.tfrecord"
    made = [data for _, data in mutants(list(RECORDS.values()), seed=0, count=len(MUTATORS))]
    write_records(path, made)
    assert [r.data for r in read_records(path)] == made


def _read_all(path):
    errors = []
    records = list(read_records(path, handler=lambda err: errors.append(err) or True))
    return records, errors


@pytest.mark.parametrize("seed", range(4))
def test_framing_mutants_break_what_they_name(tmp_path, seed):
    payloads = [b"first record", bytes(range(200)), b"third"]
    body = b"".join(record_frame(p) for p in payloads)
    for name, mutator in FRAMING_MUTATORS.items():
        mutated = mutator(body, np.random.default_rng(seed))
        assert mutated == mutator(body, np.random.default_rng(seed)) and mutated != body
        path = tmp_path / f"{name}.tfrecord"
        path.write_bytes(mutated)
        records, errors = _read_all(path)
        assert len(errors) == 1, name
        (err,) = errors
        broken = err.record
        assert [r.data for r in records][:broken] == payloads[:broken], name
        if name == "frame_bad_data_crc":
            assert (err.kind, err.field) == ("bad_crc", "data")
            assert [r.index for r in records] == [i for i in range(3) if i != broken]  # the others still read
        elif name == "frame_bad_length_crc":
            assert (err.kind, err.field) == ("bad_crc", "length") and len(records) == broken
        elif name == "frame_huge_length":
            (claim,) = struct.unpack_from("<Q", mutated, sum(16 + len(p) for p in payloads[:broken]))
            assert claim >= 2**31 and err.kind == "truncated" and len(records) == broken
        else:
            assert err.kind == "truncated" and len(records) == broken and len(mutated) < len(body)
