"""ZarrScenes: random access by index and id, the same tensors as the WebDataset path."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.train


def _assert_batches_equal(a, b):
    import torch

    ta, tb = a.dense().tensors(), b.dense().tensors()
    assert set(ta) == set(tb) and "raster_map" in ta
    for name in ta:
        if name == "stream":
            continue  # where the item came from differs by design
        assert ta[name].dtype == tb[name].dtype and torch.equal(ta[name], tb[name]), name
    assert a.scenario_id == b.scenario_id


@pytest.mark.parametrize("view", ["scene", "agent"])
def test_zarr_and_webdataset_give_identical_tensors_for_every_scene(shard_dir, samples, view):
    from kraken.data import ShardStream, ZarrScenes, collate

    zarr = ZarrScenes(str(shard_dir / "manifest.json"), view=view)
    streamed = list(ShardStream(str(shard_dir / "manifest.json"), view=view, shuffle_buffer=0))
    assert len(streamed) == len(zarr)
    seen = set()
    for item in streamed:
        sid = item.sample.scenario_id
        index = zarr.index_of(sid, item.target if view == "agent" else None)
        _assert_batches_equal(collate([item]), collate([zarr[index]]))
        seen.add((sid, item.target))
    assert len(seen) == len(zarr) and {s for s, _ in seen} == {s.scenario_id for s in samples}


def test_lookup_and_loader(shard_dir, samples):
    from torch.utils.data import DataLoader

    from kraken.data import ZarrScenes, collate

    paths = sorted(str(p) for p in (shard_dir / "shards").glob("*.zarr"))
    scenes = ZarrScenes(paths)
    assert len(scenes) == len(samples) and sorted(scenes.scenario_ids) == sorted(s.scenario_id for s in samples)
    sid = samples[5].scenario_id
    assert scenes[scenes.index_of(sid)].sample.scenario_id == sid
    assert scenes[-1].stream == (-1, -1, len(scenes) - 1)
    agents = ZarrScenes(paths, view="agent")
    assert len(agents) == sum(int(s.is_predict.sum()) for s in samples)
    assert [agents[i].target for i in agents.indices_of(sid)] == list(samples[5].is_predict.nonzero()[0])
    with pytest.raises(KeyError, match="no scenario"):
        scenes.index_of("nope")
    with pytest.raises(KeyError, match="no tracks_to_predict agent at index 999"):
        agents.index_of(sid, 999)
    with pytest.raises(IndexError):
        scenes[len(scenes)]
    with pytest.raises(ValueError, match="is in two stores"):
        ZarrScenes(paths + paths[:1])
    loader = DataLoader(agents, batch_size=8, num_workers=2, collate_fn=collate, shuffle=True)
    assert sum(len(b) for b in loader) == len(agents)
