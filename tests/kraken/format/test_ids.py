"""kraken.format.ids: exact repeats of scenario ids of any content, and validate's index of them."""

from __future__ import annotations

from kraken.format.ids import first_occurrences, id_keys, key_id
from kraken.inspect.check import _SeenIds

AWKWARD = ["", "a", "a\x00", "\x00", "é", "a\x01", "x" * 300, "\u2603\x00\x00"]


def test_keys_of_awkward_ids_read_back_and_stay_distinct():
    keys = id_keys(AWKWARD)
    assert [key_id(k) for k in keys] == AWKWARD
    joined, first = first_occurrences([keys[:3], keys[3:]])
    assert first.tolist() == list(range(len(AWKWARD)))
    assert first_occurrences([])[1].tolist() == []


def test_first_occurrence_across_arrays_of_different_widths():
    joined, first = first_occurrences([id_keys(["ab", "a"]), id_keys(["a", "x" * 40, "ab"]), id_keys([])])
    assert first.tolist() == [0, 1, 1, 3, 0]
    assert key_id(joined[3]) == "x" * 40


def test_validates_index_finds_repeats_and_the_shard_of_an_id():
    seen = _SeenIds()
    seen.add("s0.tar", ["a", "a\x00", "b"])
    seen.add("s1.tar", [])
    seen.add("s2.tar", ["b", "é", "a"])
    assert seen.repeats() == ["s2.tar: scenario id b also in s0.tar", "s2.tar: scenario id a also in s0.tar"]
    assert [seen.shard_of(s) for s in ("a", "a\x00", "é", "c", "a\x00\x00", "x" * 100, None)] == [
        "s0.tar",
        "s0.tar",
        "s2.tar",
        None,
        None,
        None,
        None,
    ]
    empty = _SeenIds()
    assert empty.repeats() == [] and empty.shard_of("a") is None
