"""ShardStream: an IterableDataset over WebDataset tar shards, split by node and worker, shuffled
by (seed, epoch), decoded with kraken.format, resumable from a saved position.

    ds = ShardStream("out/manifest.json", view="agent", seed=7, shuffle_buffer=256)
    loader = DataLoader(ds, batch_size=64, num_workers=2, collate_fn=collate, pin_memory=True)
    for epoch in range(n):
        ds.set_epoch(epoch)
        tracker = PositionTracker(loader)
        for batch in loader:
            tracker.update(batch)
            ...
            save({"data": tracker.position().to_dict(), ...})      # any time
    # later: ds.resume(StreamPosition.from_dict(saved["data"])) before iterating

The stages, each a webdataset stage where webdataset has the right one (one DataPipeline,
built in each DataLoader worker when it starts iterating):
    wds.SimpleShardList(urls, seed)    shard order; shuffled with seed(seed, epoch), the same
                                       on every rank
    split_by_node(rank, world_size)    shard i goes to rank i % world_size
    wds.split_by_worker                then to worker (i // world_size) % num_workers
    read_shards                        each shard read whole and checked (shards.read_tar_shard);
                                       a bad one goes to the handler
    wds.shuffle(buffer, seed)          sample shuffle buffer of raw (still compressed, ~30 KB)
                                       samples, seed(seed, epoch, rank, worker)
    decode_items                       skips what a resumed position already consumed, decodes
                                       with kraken.format.decode_members, expands the view

Why split_by_node is ours: webdataset's reads the rank inside the DataLoader worker, from
RANK/WORLD_SIZE or torch.distributed. A worker made by spawn or forkserver has no process group,
and torch.multiprocessing.spawn sets no RANK, so every rank would read every shard. The rank and
world size are resolved once, where the dataset is built (after init_process_group), and carried.

Position and resume. Every (rank, worker) stream of an epoch is a pure function of (shard list,
seed, epoch, world size, number of workers, shuffle buffer, view). The position is the epoch and,
for every stream, the number of items consumed from it (kraken.data.position.StreamPosition).
Resuming regenerates each stream and drops its first `consumed` items before decoding them: raw
samples are still read and shuffled (I/O only), and in agent mode agents.ktb is decoded to count
a scene's items; nothing already consumed is yielded again, nothing else is dropped. A resume
needs the same world size, workers, seed, shards, buffer and view (checked, ValueError otherwise).

Errors: a bad shard stops the run unless the caller asks to skip it, and what is skipped is
counted and logged, never dropped silently. `handler` decides. The default, kraken.data.errors.reraise, stops at a
missing, truncated, unreadable shard, one of an unknown contract version or holding a pickle
member, with a ShardError naming the shard. kraken.data.errors.skip (or "skip") skips the shard,
or one undecodable sample, counts it and logs a warning; the counts reach the main process in
each item (Item.errors -> Batch.errors -> PositionTracker.errors).
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections.abc import Callable, Iterator

import torch.utils.data

from kraken.data.errors import ErrorCounts, reraise, resolve_handler
from kraken.data.shards import Shard, expand_shards, read_tar_shard
from kraken.data.views import Item, check_contents, check_rasters, check_vectors, check_view, count_items, targets_of
from kraken.errors import FormatError, ShardError, UserError
from kraken.format import decode_members
from kraken.format.members import RasterBuffers

__all__ = ["ShardStream", "derive_seed", "split_by_node", "read_shards", "decode_items", "distributed_info"]


def derive_seed(*parts) -> int:
    """A 64-bit seed from the parts (stable across processes and Python versions)."""
    return int.from_bytes(hashlib.sha256(json.dumps(parts).encode()).digest()[:8], "little")


def distributed_info() -> tuple[int, int]:
    """(rank, world_size) from torch.distributed when initialized, else RANK/WORLD_SIZE, else (0, 1)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    import os

    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def split_by_node(src: Iterator[dict], rank: int, world_size: int) -> Iterator[dict]:
    """Shard i of the (shuffled) list goes to rank i % world_size."""
    return itertools.islice(src, rank, None, world_size)


def read_shards(src: Iterator[dict], expected: dict[str, int | None], handler: Callable, errors: ErrorCounts):
    """{"url"} -> the shard's raw samples, in tar order; a bad shard goes to the handler."""
    for entry in src:
        url = entry["url"]
        try:
            samples = read_tar_shard(url, expected.get(url))
        except ShardError as err:
            if handler(err):
                errors.add(err, whole_shard=True)
                continue
            return
        yield from samples


def decode_items(
    src: Iterator[dict],
    *,
    view: str,
    skip: int,
    handler: Callable,
    errors: ErrorCounts,
    rank: int,
    worker: int,
    rasters: str = "sparse",
    contents: tuple[str, ...] | None = None,
    vectors: str = "full",
) -> Iterator[Item]:
    """Raw samples -> Items, dropping the first `skip` items of the stream undecoded."""
    index = 0
    sparse = check_rasters(rasters) == "sparse"
    buffers = None if sparse else RasterBuffers()
    for raw in src:
        if index < skip:
            n = count_items(raw, view)
            if index + n <= skip:
                index += n
                continue
        try:
            sample = decode_members(
                raw,
                where=raw["__key__"],
                buffers=buffers,
                sparse=sparse,
                contents=contents,
                map_points=vectors == "points",
            )
        except FormatError as err:
            exn = ShardError(raw["__url__"], "sample", str(err))
            if handler(exn):
                errors.add(exn, whole_shard=False)
                index += count_items(raw, view)  # the same count the skipping path uses
                continue
            return
        report = errors.snapshot() if (errors.shards or errors.samples) else None
        for target in targets_of(sample.is_predict, view):
            if index >= skip:
                yield Item(sample, target, (rank, worker, index), report)
            index += 1


class ShardStream(torch.utils.data.IterableDataset):
    """Scenes (or agents) from WebDataset tar shards, for training (see the module docstring).

    Args:
      shards: a manifest.json path, a brace pattern ("a-{000000..000009}.tar", "::" between
        several), or a list of paths / URLs / kraken.data.shards.Shard. URLs: `pipe:...`,
        http(s), and gs://, s3://, ... through fsspec.
      view: "scene" (one item per scene) or "agent" (one per tracks_to_predict agent).
      rasters: "sparse" (Sample.sparse_raster: the batch carries the non-zero entries and
        expands them where it is used, kraken.data.raster) or "dense" (raster_map and
        raster_velocity, as a dense batch holds them).
      contents: what of each sample to decode: ("rasters",), ("vectors",) or both; None (the
        default): all it holds. A raster model reads ("rasters",) and a vector model
        ("vectors",): the other member is then not decoded (kraken.format.decode_members).
      vectors: "full" (Sample.roadgraph and signals) or "points" (Sample.map_points: the map's
        points, counts, kinds and types, all the polyline view reads, and the cheaper decode).
      seed: base seed of the shard and sample shuffles.
      epoch: the epoch to start at (set_epoch changes it).
      shuffle_shards: shuffle the shard list each epoch (seed(seed, epoch), identical on all ranks).
      shuffle_buffer: size of the sample shuffle buffer per worker (raw samples, ~30 KB each);
        0 or 1 disables it.
      handler: "raise" / kraken.data.errors.reraise (default: stop at the first bad shard), "skip"
        / kraken.data.errors.skip (skip and count), or a webdataset-style callable(exn) -> bool.
      rank, world_size: this process's place among the data-parallel ranks; by default from
        torch.distributed (initialize it first) or the RANK / WORLD_SIZE variables.

    Raises:
      ValueError: bad arguments, no shards, or the same shard listed twice.
    """

    def __init__(
        self,
        shards,
        *,
        view: str = "scene",
        rasters: str = "sparse",
        contents: tuple[str, ...] | None = None,
        vectors: str = "full",
        seed: int = 0,
        epoch: int = 0,
        shuffle_shards: bool = True,
        shuffle_buffer: int = 256,
        handler: str | Callable = reraise,
        rank: int | None = None,
        world_size: int | None = None,
    ):
        super().__init__()
        self.shards: list[Shard] = expand_shards(shards)
        urls = [s.url for s in self.shards]
        if len(set(urls)) != len(urls):
            dup = sorted({u for u in urls if urls.count(u) > 1})
            raise ValueError(f"shards should be listed once each, got {dup[:3]} more than once")
        self.view = check_view(view)
        self.rasters = check_rasters(rasters)
        self.contents = check_contents(contents)
        self.vectors = check_vectors(vectors)
        if shuffle_buffer < 0:
            raise ValueError(f"shuffle_buffer should be >= 0, got {shuffle_buffer}")
        self.seed, self.epoch = int(seed), int(epoch)
        self.shuffle_shards, self.shuffle_buffer = bool(shuffle_shards), int(shuffle_buffer)
        self.handler = resolve_handler(handler)
        if (rank is None) != (world_size is None):
            raise ValueError(f"rank and world_size should be given together, got rank={rank}, world_size={world_size}")
        if rank is None:
            rank, world_size = distributed_info()
        if not 0 <= rank < world_size:
            raise ValueError(f"rank should be in [0, world_size={world_size}), got {rank}")
        self.rank, self.world_size = int(rank), int(world_size)
        self._resume: dict | None = None  # {"epoch", "consumed": {worker: n}, "num_workers"}

    @property
    def num_scenes(self) -> int | None:
        """Scenes in all shards, when the manifest gave every count."""
        counts = [s.scenes for s in self.shards]
        return None if None in counts else sum(counts)

    def set_epoch(self, epoch: int) -> None:
        """Selects the epoch (the shuffles' seeds). Call before iterating, as with
        DistributedSampler; with DataLoader(persistent_workers=True) it does not reach the workers."""
        self.epoch = int(epoch)

    def fingerprint(self, num_workers: int) -> dict:
        """What a position is valid for: a resume must match all of it."""
        names = [s.url.rsplit("/", 1)[-1] for s in self.shards]
        return {
            "seed": self.seed,
            "world_size": self.world_size,
            "num_workers": max(1, int(num_workers)),
            "view": self.view,
            "shuffle_buffer": self.shuffle_buffer,
            "shuffle_shards": self.shuffle_shards,
            "shards": hashlib.sha256("\n".join(names).encode()).hexdigest()[:16],
        }

    def resume(self, position) -> None:
        """Continues from `position` (kraken.data.position.StreamPosition): sets its epoch, and
        the first iteration of that epoch skips what the position says was consumed.

        Raises:
          UserError (a ValueError): the position was saved with other settings, or does not cover this rank.
        """
        mine = self.fingerprint(position.fingerprint.get("num_workers", 1))
        diffs = [
            f"{k}: {position.fingerprint.get(k)!r} saved, {v!r} here"
            for k, v in mine.items()
            if position.fingerprint.get(k) != v
        ]
        if diffs:
            raise UserError(
                f"position was saved with other data settings ({'; '.join(diffs)}); "
                "resume needs the same shards, seed, view, buffer, world size and workers"
            )
        consumed = position.for_rank(self.rank)
        self.epoch = position.epoch
        self._resume = {
            "epoch": position.epoch,
            "consumed": consumed,
            "num_workers": position.fingerprint["num_workers"],
        }

    def skip_counts(self, num_workers: int) -> dict[int, int]:
        """Items to skip per worker in the current epoch (empty when not resuming it)."""
        if self._resume is None or self._resume["epoch"] != self.epoch:
            return {}
        if self._resume["num_workers"] != max(1, num_workers):
            raise UserError(
                f"position was saved with {self._resume['num_workers']} DataLoader workers per rank, "
                f"this loader has {max(1, num_workers)}: resume with the same num_workers"
            )
        return self._resume["consumed"]

    def pipeline(self, worker: int, num_workers: int):
        """The webdataset DataPipeline of one (rank, worker) stream in the current epoch."""
        import webdataset as wds

        skip = self.skip_counts(num_workers).get(worker, 0)
        errors = ErrorCounts()
        stages = [
            wds.SimpleShardList(
                [s.url for s in self.shards],
                seed=derive_seed(self.seed, self.epoch, "shards") if self.shuffle_shards else None,
            ),
            wds.filters.pipelinefilter(split_by_node)(self.rank, self.world_size),
            wds.split_by_worker,
            wds.filters.pipelinefilter(read_shards)({s.url: s.scenes for s in self.shards}, self.handler, errors),
        ]
        if self.shuffle_buffer > 1:
            seed = derive_seed(self.seed, self.epoch, self.rank, worker, "samples")
            stages.append(wds.shuffle(self.shuffle_buffer, initial=self.shuffle_buffer, seed=seed))
        stages.append(
            wds.filters.pipelinefilter(decode_items)(
                view=self.view,
                skip=skip,
                handler=self.handler,
                errors=errors,
                rank=self.rank,
                worker=worker,
                rasters=self.rasters,
                contents=self.contents,
                vectors=self.vectors,
            )
        )
        return wds.DataPipeline(*stages)

    def __iter__(self) -> Iterator[Item]:
        import webdataset as wds

        # The same worker numbering wds.split_by_worker uses (WORKER / NUM_WORKERS or torch's).
        _, _, worker, num_workers = wds.utils.pytorch_worker_info()
        return iter(self.pipeline(worker, num_workers))
