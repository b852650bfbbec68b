"""Shard assignment is a pure function of the per-file record counts."""

from __future__ import annotations

import types

import pytest

from pipelines.shard import plan_layout

pytestmark = pytest.mark.etl


def _framings(*slots):
    # plan_layout takes the framing scan's results in any order.
    items = [
        types.SimpleNamespace(file=types.SimpleNamespace(index=i, path=f"f{i}"), compression=None, slots=n)
        for i, n in enumerate(slots)
    ]
    return list(reversed(items))


def test_contiguous_blocks_span_files_and_skip_empty_ones():
    layout = plan_layout(_framings(4, 0, 3, 2), scenes_per_shard=3)
    assert layout.total == 9 and layout.num_shards == 3 and layout.starts == (0, 4, 4, 7)
    assert [layout.shard_of(0, r) for r in range(4)] == [0, 0, 0, 1]
    assert [layout.shard_of(2, r) for r in range(3)] == [1, 1, 2]
    assert layout.shard_files(0) == [(0, 0, 3)]
    assert layout.shard_files(1) == [(0, 3, 1), (2, 0, 2)]
    assert layout.shard_files(2) == [(2, 2, 1), (3, 0, 2)]


def test_every_record_is_in_exactly_one_shard():
    for slots in [(1,), (5, 5), (0, 7, 0, 1, 9), (3, 3, 3)]:
        for per_shard in (1, 2, 3, 7, 100):
            layout = plan_layout(_framings(*slots), per_shard)
            covered = [
                (f, first + k)
                for s in range(layout.num_shards)
                for f, first, n in layout.shard_files(s)
                for k in range(n)
            ]
            assert covered == [(f, r) for f, n in enumerate(slots) for r in range(n)]
            assert all(
                layout.shard_of(f, r) == s
                for s in range(layout.num_shards)
                for f, first, n in layout.shard_files(s)
                for r in range(first, first + n)
            )


def test_no_input_gives_no_shards():
    assert plan_layout(_framings(0, 0), 3).num_shards == 0
