"""find_id_groups and the packed framing: exact ids of any content, every copy of a repeated id."""

from __future__ import annotations

import array
import pickle
import tracemalloc

import numpy as np
import pytest

from pipelines.read import FileFraming, InputFile, pack_ids, unpack_ids
from pipelines.shard import find_id_groups

pytestmark = pytest.mark.etl

AWKWARD_IDS = ["", "a", "a\x00", "\x00", "é", "a\x01", "x" * 300, "\u2603\x00\x00"]


def framing(index: int, ids: list) -> FileFraming:
    return FileFraming(
        InputFile(index, f"/in/{index}.tfrecord", 0), None, len(ids), array.array("q", range(len(ids))), pack_ids(ids)
    )


@pytest.mark.parametrize("ids", [[], [None], ["", None, ""], AWKWARD_IDS, [None] + AWKWARD_IDS + [None]])
def test_packed_ids_unpack_to_the_same_ids(ids):
    assert unpack_ids(pack_ids(ids)) == tuple(ids)
    assert framing(0, ids).scenario_ids() == tuple(ids)


def test_id_groups_hold_every_record_of_a_repeated_id_in_input_order_whatever_the_order_given():
    files = [framing(2, ["b", "a", None, "a"]), framing(0, ["a", "c", None]), framing(1, ["c", "d", "b"])]
    expected = [
        ("a", ((0, 0), (2, 1), (2, 3))),
        ("c", ((0, 1), (1, 0))),
        ("b", ((1, 2), (2, 0))),
    ]
    assert find_id_groups(files) == expected
    assert find_id_groups(files[::-1]) == expected


def test_ids_differing_only_in_nul_bytes_or_length_are_distinct_and_exact():
    assert find_id_groups([framing(0, AWKWARD_IDS), framing(1, [None, None])]) == []
    again = find_id_groups([framing(0, AWKWARD_IDS), framing(1, AWKWARD_IDS[::-1])])
    n = len(AWKWARD_IDS)
    assert again == [(sid, ((0, i), (1, n - 1 - i))) for i, sid in enumerate(AWKWARD_IDS)]


def test_unreadable_ids_are_in_no_group():
    assert find_id_groups([framing(0, [None, None]), framing(1, [None])]) == []
    assert find_id_groups([]) == []


def test_a_framing_of_100k_records_takes_tens_of_bytes_a_record_once_unpickled():
    # The layout step unpickles every file's framing in one process; an object per record
    # (a str and an int in tuples) took ~113 bytes a record there.
    ids = [f"{i:016x}" for i in range(100_000)]
    blob = pickle.dumps(framing(0, ids))
    tracemalloc.start()
    try:
        loaded = pickle.loads(blob)
        held = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert loaded.scenario_ids() == tuple(ids)
    assert held < 100_000 * 30  # 16 id bytes, a separator and an 8-byte offset each


@pytest.mark.parametrize("ids", [[], [None], AWKWARD_IDS, [None] + AWKWARD_IDS + [None]])
def test_a_pickled_framing_loads_back_equal(ids):
    plain = framing(3, ids)
    gzip = FileFraming(InputFile(4, "/in/4.tfrecord.gz", 10), "GZIP", len(ids), packed_ids=pack_ids(ids))
    for f in (plain, gzip):
        back = pickle.loads(pickle.dumps(f))
        assert back == f and back.scenario_ids() == tuple(ids) and back.offsets.typecode == "q"


def test_a_framing_travels_in_fewer_bytes_than_it_holds():
    # Every file's framing crosses to the layout step (and, on the local runner, through the
    # launcher, which buffers copies of it): pickled, it is compressed. WOMD ids are 16 hex
    # digits; records here are 5 KB to 2 MB long.
    rng = np.random.default_rng(0)
    n = 100_000
    ids = [f"{v:016x}" for v in rng.integers(0, 2**63, n)]
    offsets = np.concatenate([[0], np.cumsum(rng.integers(5_000, 2_000_000, n - 1))])
    f = FileFraming(
        InputFile(0, "/in/0.tfrecord", int(offsets[-1])), None, n, array.array("q", offsets.tobytes()), pack_ids(ids)
    )
    held = len(f.packed_ids) + 8 * n
    wire = len(pickle.dumps(f))
    assert pickle.loads(pickle.dumps(f)) == f
    assert wire < 0.6 * held, (wire / n, held / n)
