"""Shard assignment: which output shard every input record goes to, as a pure function of the input.

Record r of input file f (f = position in the sorted list of input paths) has the global index
g = start[f] + r, where start[f] is the number of record slots in files 0..f-1, and goes to
shard g // scenes_per_shard. Shards are contiguous runs of the input, in input order, the last
one possibly shorter; a shard may span two files.

Why this and not a hash: it needs no global sort, only the per-file record counts, which a
framing scan (12-byte headers and seeks, no decoding; pipelines.read) gives cheaply; a resumed
run recomputes exactly the same layout, so it can skip the finished shards before reading
them; and a shard's content does not depend on the runner, the worker count or the order in
which bundles run (the shards' names: kraken.format.manifest.shard_name). A record that turns out to be bad still holds its slot: it is reported in
its shard's dead letters, and the shards after it do not move.
"""

from __future__ import annotations

import bisect
import dataclasses
from collections.abc import Iterable

import numpy as np

from kraken.format.ids import first_occurrences, id_keys, key_id

__all__ = ["ShardLayout", "plan_layout", "find_id_groups"]


@dataclasses.dataclass(frozen=True)
class ShardLayout:
    """Which shard every record belongs to: global index // scenes_per_shard.

    Attributes:
      scenes_per_shard: records per shard (the last shard may hold fewer).
      files: (path, compression, slots) per input file, in index order.
      starts: global index of each file's first slot.
      total: all slots of all files.
    """

    scenes_per_shard: int
    files: tuple[tuple[str, str | None, int], ...]
    starts: tuple[int, ...]
    total: int

    @property
    def num_shards(self) -> int:
        return -(-self.total // self.scenes_per_shard)

    def shard_of(self, file_index: int, record: int) -> int:
        return (self.starts[file_index] + record) // self.scenes_per_shard

    def shard_files(self, shard: int) -> list[tuple[int, int, int]]:
        """(file index, first record, count) of the parts of each file that make up a shard."""
        lo, hi = shard * self.scenes_per_shard, min((shard + 1) * self.scenes_per_shard, self.total)
        parts = []
        f = bisect.bisect_right(self.starts, lo) - 1
        while f < len(self.files) and self.starts[f] < hi:
            first = max(lo, self.starts[f]) - self.starts[f]
            last = min(hi, self.starts[f] + self.files[f][2]) - self.starts[f]
            if last > first:
                parts.append((f, first, last - first))
            f += 1
        return parts


def plan_layout(framings: Iterable, scenes_per_shard: int) -> ShardLayout:
    """The shard layout from the framing of every input file (any order in, index order used)."""
    ordered = sorted(framings, key=lambda f: f.file.index)
    starts, total = [], 0
    for framing in ordered:
        starts.append(total)
        total += framing.slots
    return ShardLayout(
        scenes_per_shard=scenes_per_shard,
        files=tuple((f.file.path, f.compression, f.slots) for f in ordered),
        starts=tuple(starts),
        total=total,
    )


def find_id_groups(framings: Iterable) -> list[tuple[str, tuple[tuple[int, int], ...]]]:
    """Every scenario id that the framing read at more than one record, with those records.

    Returns:
      (scenario id, ((file index, record), ...)) per such id, its records in input order (file
      index, then record), the groups in the order of their first record. A pure function of the
      sorted input. Records whose id cannot be read (FileFraming.scenario_ids() None) are in no
      group. Which copy is kept is decided later, by reading them (pipelines.duplicates).

    One sort of a fixed-width byte array, not a dict of every id: at 100k records the dict
    would be ~16 MB of objects in one worker, the array is ~2 MB.
    """
    keys, where = [], []
    for framing in sorted(framings, key=lambda f: f.file.index):
        readable = [(r, sid) for r, sid in enumerate(framing.scenario_ids()) if sid is not None]
        if readable:
            keys.append(id_keys(sid for _, sid in readable))
            where.append(np.array([(framing.file.index, r) for r, _ in readable], dtype=np.int64))
    if not keys:
        return []
    ids, first = first_occurrences(keys)
    where = np.concatenate(where)
    repeated = np.isin(first, first[first != np.arange(len(ids))])
    rows = np.flatnonzero(repeated)
    rows = rows[np.lexsort((rows, first[rows]))]  # by first occurrence, then input order
    groups: dict[int, list[tuple[int, int]]] = {}
    for i in rows:
        groups.setdefault(int(first[i]), []).append((int(where[i, 0]), int(where[i, 1])))
    return [(key_id(ids[f]), tuple(copies)) for f, copies in groups.items()]
