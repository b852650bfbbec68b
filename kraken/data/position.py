"""Where a streaming epoch stands: StreamPosition (saved in checkpoints) and PositionTracker.

A position is the epoch plus, for every (rank, DataLoader worker) stream, how many items the
training loop received from it. Each stream is deterministic (kraken.data.stream), so resuming
regenerates it and drops that many items. Items a DataLoader had prefetched but not handed out
are not counted, so they come again after a resume: what counts is what the loop saw.

    tracker = PositionTracker(loader)           # after ds.set_epoch(epoch) / ds.resume(...)
    for batch in loader:
        tracker.update(batch)
    position = gather_position(tracker.position())   # all ranks' streams (collective call)
    json.dump(position.to_dict(), f)
    ...
    ds.resume(StreamPosition.from_dict(json.load(f)))
"""

from __future__ import annotations

import dataclasses

__all__ = ["StreamPosition", "PositionTracker", "gather_position", "POSITION_VERSION"]

POSITION_VERSION = 1


@dataclasses.dataclass(frozen=True)
class StreamPosition:
    """Attributes:
    epoch: the epoch the counts belong to.
    consumed: {(rank, worker): items consumed} for every stream of the ranks it covers.
    fingerprint: the settings the counts are valid for (ShardStream.fingerprint).
    """

    epoch: int
    consumed: dict
    fingerprint: dict

    def ranks(self) -> set[int]:
        return {r for r, _ in self.consumed}

    def for_rank(self, rank: int) -> dict[int, int]:
        """{worker: items consumed} of one rank.

        Raises:
          ValueError: the position holds no stream of that rank (e.g. one rank's own position
            loaded on another rank: gather_position first).
        """
        if rank not in self.ranks():
            raise ValueError(
                f"position covers ranks {sorted(self.ranks())}, not rank {rank}: save the position "
                "of every rank (gather_position) and resume each rank from it"
            )
        return {w: n for (r, w), n in self.consumed.items() if r == rank}

    @property
    def total(self) -> int:
        return sum(self.consumed.values())

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {
            "version": POSITION_VERSION,
            "epoch": self.epoch,
            "fingerprint": dict(self.fingerprint),
            "consumed": {f"{r}/{w}": n for (r, w), n in sorted(self.consumed.items())},
        }

    @classmethod
    def from_dict(cls, data: dict) -> StreamPosition:
        if data.get("version") != POSITION_VERSION:
            raise ValueError(f"position version should be {POSITION_VERSION}, got {data.get('version')!r}")
        consumed = {}
        for key, n in data["consumed"].items():
            r, w = key.split("/")
            consumed[(int(r), int(w))] = int(n)
        return cls(int(data["epoch"]), consumed, dict(data["fingerprint"]))

    @staticmethod
    def merge(positions) -> StreamPosition:
        """One position from several ranks' (same epoch and settings).

        Raises:
          ValueError: positions of different epochs or settings.
        """
        positions = list(positions)
        first = positions[0]
        consumed = {}
        for p in positions:
            if p.epoch != first.epoch or p.fingerprint != first.fingerprint:
                raise ValueError(
                    f"positions to merge should share epoch and settings, got epoch {p.epoch} "
                    f"{p.fingerprint} and epoch {first.epoch} {first.fingerprint}"
                )
            for key, n in p.consumed.items():
                consumed[key] = max(n, consumed.get(key, 0))
        return StreamPosition(first.epoch, consumed, first.fingerprint)


class PositionTracker:
    """Counts what the loop received from each stream of this rank, from the batches' `stream`.

    Args:
      loader: a DataLoader over a ShardStream (its num_workers and dataset are read), or the
        ShardStream itself when iterated without a DataLoader.
    """

    def __init__(self, loader):
        dataset = getattr(loader, "dataset", loader)
        num_workers = max(1, getattr(loader, "num_workers", 0))
        self.rank = dataset.rank
        self.epoch = dataset.epoch
        self.fingerprint = dataset.fingerprint(num_workers)
        start = dataset.skip_counts(num_workers)
        self.consumed = {(self.rank, w): start.get(w, 0) for w in range(num_workers)}
        self._errors: dict = {}

    def update(self, batch) -> None:
        """Records a batch (kraken.data.batch.Batch) as consumed."""
        for rank, worker, index in batch.stream.tolist():
            key = (rank, worker)
            if key not in self.consumed:
                raise ValueError(
                    f"batch holds an item of stream {key}, the tracker follows rank {self.rank} with "
                    f"{len(self.consumed)} workers"
                )
            self.consumed[key] = max(self.consumed[key], index + 1)
        self._errors.update(batch.errors)

    def position(self) -> StreamPosition:
        return StreamPosition(self.epoch, dict(self.consumed), dict(self.fingerprint))

    @property
    def errors(self) -> dict:
        """{"shards": n, "samples": n, "messages": [...]}: what this rank's workers skipped so far
        (as far as the batches received tell; a worker reports with its next item)."""
        reports = self._errors.values()
        return {
            "shards": sum(r[0] for r in reports),
            "samples": sum(r[1] for r in reports),
            "messages": [m for r in reports for m in r[2]],
        }


def gather_position(position: StreamPosition) -> StreamPosition:
    """All ranks' positions merged (a collective: every rank calls it); the position itself when
    torch.distributed is not initialized."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()):
        return position
    out = [None] * dist.get_world_size()
    dist.all_gather_object(out, position)
    return StreamPosition.merge(out)
