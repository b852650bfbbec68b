"""ShardStream: exactly-once epochs, seeded order, views, resume, shard sources."""

from __future__ import annotations

import json
from collections import Counter

import pytest

pytestmark = pytest.mark.train


def _keys(loader_or_ds, tracker=None, stop_after=None):
    keys = []
    for n, batch in enumerate(loader_or_ds):
        if stop_after is not None and n == stop_after:
            break
        if tracker is not None:
            tracker.update(batch)
        keys += list(zip(batch.scenario_id, batch.target.tolist()))
    return keys


def _loader(ds, workers=2, batch_size=3, **kw):
    from torch.utils.data import DataLoader

    from kraken.data import collate

    return DataLoader(ds, batch_size=batch_size, num_workers=workers, collate_fn=collate, **kw)


def _expected(samples, view):
    if view == "scene":
        return Counter((s.scenario_id, -1) for s in samples)
    return Counter((s.scenario_id, int(i)) for s in samples for i in s.is_predict.nonzero()[0])


@pytest.mark.parametrize("view", ["scene", "agent"])
def test_one_epoch_yields_every_item_once_with_two_workers(tar_paths, samples, view):
    from kraken.data import ShardStream

    ds = ShardStream(tar_paths, view=view, seed=3, shuffle_buffer=4)
    keys = _keys(_loader(ds))
    assert Counter(keys) == _expected(samples, view)


def test_order_depends_on_seed_and_epoch_only(tar_paths, samples):
    from kraken.data import ShardStream

    def order(seed, epoch):
        ds = ShardStream(tar_paths, seed=seed, shuffle_buffer=4)
        ds.set_epoch(epoch)
        return _keys(_loader(ds))

    first = order(1, 0)
    assert order(1, 0) == first
    assert order(1, 1) != first and sorted(order(1, 1)) == sorted(first)
    assert order(2, 0) != first
    # Without shuffles, shards in list order and samples in tar order.
    plain = ShardStream(tar_paths, shuffle_shards=False, shuffle_buffer=0)
    in_tar_order = [
        s.scenario_id
        for k in range(0, len(samples), 2)
        for s in sorted(samples[k : k + 2], key=lambda s: s.scenario_id)
    ]
    assert [k for k, _ in _keys(_loader(plain, workers=0))] == in_tar_order


def test_items_carry_their_stream_position(tar_paths):
    from kraken.data import ShardStream

    ds = ShardStream(tar_paths, view="agent", seed=0, shuffle_buffer=4)
    by_worker = {}
    for batch in _loader(ds):
        for rank, worker, index in batch.stream.tolist():
            by_worker.setdefault((rank, worker), []).append(index)
    assert sorted(by_worker) == [(0, 0), (0, 1)]
    for indices in by_worker.values():
        assert indices == list(range(len(indices)))


@pytest.mark.parametrize("view,workers,stop", [("scene", 2, 3), ("agent", 2, 5), ("agent", 0, 4)])
def test_resume_gives_exactly_the_rest_of_the_epoch(tar_paths, samples, tmp_path, view, workers, stop):
    from kraken.data import PositionTracker, ShardStream, StreamPosition

    ds = ShardStream(tar_paths, view=view, seed=11, shuffle_buffer=4)
    ds.set_epoch(2)
    loader = _loader(ds, workers=workers)
    tracker = PositionTracker(loader)
    first = _keys(loader, tracker, stop_after=stop)
    saved = tmp_path / "position.json"
    saved.write_text(json.dumps(tracker.position().to_dict()))

    again = ShardStream(tar_paths, view=view, seed=11, shuffle_buffer=4)
    again.resume(StreamPosition.from_dict(json.loads(saved.read_text())))
    assert again.epoch == 2
    loader = _loader(again, workers=workers)
    tracker = PositionTracker(loader)
    rest = _keys(loader, tracker)
    assert first and rest
    assert not set(first) & set(rest)
    assert Counter(first + rest) == _expected(samples, view)
    # The uninterrupted epoch, split the same way, is the same set of items in each run.
    full = ShardStream(tar_paths, view=view, seed=11, shuffle_buffer=4, epoch=2)
    assert sorted(_keys(_loader(full, workers=workers))) == sorted(first + rest)
    # The tracker of the resumed run ends at the whole epoch.
    assert tracker.position().total == sum(_expected(samples, view).values())
    # Another epoch does not skip anything.
    again.set_epoch(3)
    assert Counter(_keys(_loader(again, workers=workers))) == _expected(samples, view)


def test_resume_refuses_other_settings(tar_paths):
    from kraken.data import PositionTracker, ShardStream

    ds = ShardStream(tar_paths, seed=1)
    position = PositionTracker(_loader(ds)).position()
    with pytest.raises(ValueError, match="seed: 1 saved, 2 here"):
        ShardStream(tar_paths, seed=2).resume(position)
    with pytest.raises(ValueError, match="world_size"):
        ShardStream(tar_paths, seed=1, rank=0, world_size=2).resume(position)
    other = ShardStream(tar_paths, seed=1)
    other.resume(position)
    with pytest.raises(ValueError, match="2 DataLoader workers per rank, this loader has 1"):
        list(_loader(other, workers=1))
    with pytest.raises(ValueError, match="not rank 1"):
        position.for_rank(1)


def test_shards_from_manifest_patterns_and_urls(shard_dir, tar_paths, samples):
    from kraken.data import ShardStream, shards_from_manifest

    shards = shards_from_manifest(str(shard_dir / "manifest.json"))
    assert [s.url for s in shards] == tar_paths and all(s.scenes == 2 for s in shards)
    assert [s.url for s in shards_from_manifest(str(shard_dir), "zarr")] == [p[:-4] + ".zarr" for p in tar_paths]
    everything = _expected(samples, "scene")
    assert ShardStream(str(shard_dir / "manifest.json")).num_scenes == len(samples)
    for source in (
        str(shard_dir / "manifest.json"),
        str(shard_dir / "shards" / "training-{000000..000007}.tar"),
        [f"file://{p}" for p in tar_paths],  # fsspec / file URLs
        [f"pipe:cat {p}" for p in tar_paths],
    ):  # webdataset's pipe: route
        assert Counter(_keys(_loader(ShardStream(source, shuffle_buffer=2), workers=0))) == everything, source


def test_fsspec_remote_route(tar_paths, samples):
    fsspec = pytest.importorskip("fsspec")
    from pathlib import Path

    from kraken.data import ShardStream

    fs = fsspec.filesystem("memory")
    urls = []
    for p in tar_paths:
        fs.pipe(f"/kraken-test/{Path(p).name}", Path(p).read_bytes())
        urls.append(f"memory://kraken-test/{Path(p).name}")
    # In-process (the memory filesystem is per process), as gs:// or s3:// would go.
    assert Counter(_keys(_loader(ShardStream(urls, shuffle_buffer=0), workers=0))) == _expected(samples, "scene")


def test_rank_splits_shards(tar_paths, samples):
    from kraken.data import ShardStream

    parts = [_keys(_loader(ShardStream(tar_paths, seed=4, rank=r, world_size=3), workers=2)) for r in range(3)]
    assert all(parts)
    assert Counter(k for p in parts for k in p) == _expected(samples, "scene")
    with pytest.raises(ValueError, match="rank should be in"):
        ShardStream(tar_paths, rank=3, world_size=3)
    with pytest.raises(ValueError, match="listed once"):
        ShardStream(tar_paths + tar_paths[:1])
    with pytest.raises(ValueError, match="view should be one of"):
        ShardStream(tar_paths, view="agents")


def test_spawned_workers_keep_the_rank_given_at_construction(tar_paths):
    # A spawned worker has no process group and no RANK variable; the dataset carries its rank,
    # so ranks 0 and 1 of 2 still read disjoint halves.
    from kraken.data import ShardStream

    halves = [
        _keys(_loader(ShardStream(tar_paths, seed=2, rank=r, world_size=2), multiprocessing_context="spawn"))
        for r in (0, 1)
    ]
    assert halves[0] and halves[1] and not set(halves[0]) & set(halves[1])
    assert len(halves[0]) + len(halves[1]) == len(tar_paths) * 2
