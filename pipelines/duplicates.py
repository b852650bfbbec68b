"""Which copy of a scenario id is kept: the first, in input order, that decodes and featurizes.

The framing scan reads each record's scenario id without reading the rest of it
(pipelines.read), so an id there is only a claim; ids claimed by more than one record form a
group (pipelines.shard.find_id_groups). `settle_copies` decides each group by reading its
copies in input order, one in memory at a time:

- a copy whose CRC fails or that is cut short has no id (its bytes are not trusted): it takes
  no part, and fails in its shard as it would alone;
- the first copy that decodes and featurizes, exactly as its shard builds it
  (pipelines.featurize.featurize_record), is kept;
- each copy before it failed to: it is built as usual and its dead letter (its own kind)
  names the kept copy (`FailedCopy`);
- each copy after it is a `duplicate` dead letter naming the kept copy, `identical` when its
  bytes equal the kept copy's, else a copy of other content (another dataset version of the
  scenario); it is never decoded (`Duplicate`);
- when no copy featurizes, every copy fails on its own.

So a damaged copy never shadows a good one, whatever the sort order, the shard boundaries or
the worker count, and where contents differ the first copy in input order that featurizes
wins: name or order the inputs so that the version to keep comes first. The verdicts depend
only on the input bytes and the config: a resumed run settles every group again (shards
already complete included) and gets the same ones.

Only records whose id occurs more than once are read here, and only until a group's kept copy
is found (a copy whose bytes equal one already tried is not featurized again); the kept copy
is featurized once more by its shard. Inside the pipeline the groups are spread over the
workers; on Beam's Dask runner, where the whole plan runs in the launcher, they are settled
there one after another.
"""

from __future__ import annotations

import hashlib

from pipelines.read import Duplicate, FailedCopy, IdGroup, read_part

__all__ = ["SettleCopies", "settle_copies"]


def settle_copies(group: IdGroup, config, split: str, input_format: str = "auto") -> list[tuple[int, object]]:
    """The verdicts of one group: (shard, Duplicate or FailedCopy) for every copy that is not
    kept and not failing on its own (module docstring); [] when no copy featurizes."""
    from kraken.womd.records import resolve_format
    from pipelines.featurize import featurize_record

    kept = None  # (part, sha256 of its bytes)
    failed: list = []  # readable copies before the kept one
    verdicts: list[tuple[int, object]] = []
    outcomes: dict[tuple[bytes, str], bool] = {}
    for part, shard in zip(group.copies, group.shards):
        records = list(read_part(part, []))  # a bad CRC or a cut: no record, no claim
        if not records:
            continue
        (rec,) = records
        digest = hashlib.sha256(rec.data).digest()
        if kept is not None:
            verdicts.append(
                (
                    shard,
                    Duplicate(
                        part.file_index,
                        part.path,
                        part.first,
                        group.scenario_id,
                        kept[0].path,
                        kept[0].first,
                        digest == kept[1],
                    ),
                )
            )
            continue
        file_format = resolve_format(input_format, part.path)
        key = (digest, file_format)
        if key not in outcomes:
            try:
                featurize_record(rec, config, split, file_format, input_format == "auto")
                outcomes[key] = True
            except Exception:  # noqa: BLE001 - any failure, as its shard will see it (pipelines.build)
                outcomes[key] = False
        if outcomes[key]:
            kept = (part, digest)
        else:
            failed.append((part, shard))
    if kept is None:
        return []
    return [
        (shard, FailedCopy(part.file_index, part.first, kept[0].path, kept[0].first)) for part, shard in failed
    ] + verdicts


class SettleCopies:
    """settle_copies with the run's featurizer config, split and input format: the callable that
    PlanShards applies to each IdGroup (picklable, so it travels to the workers)."""

    def __init__(self, config, split: str, input_format: str = "auto"):
        self._config = config
        self._split = split
        self._input_format = input_format

    def __call__(self, group: IdGroup) -> list[tuple[int, object]]:
        return settle_copies(group, self._config, self._split, self._input_format)
