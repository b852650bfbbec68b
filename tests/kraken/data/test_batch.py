"""collate: padding, masks, dtypes and shapes named after docs/FORMAT.md; pinning; testing split."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from tests.kraken.data.conftest import RASTER_SIZE, make_samples

pytestmark = pytest.mark.train


def test_collate_pads_agents_and_keeps_stored_dtypes(samples):
    import torch

    from kraken.data import Item, collate

    items = [Item(samples[0]), Item(samples[1], stream=(0, 1, 5)), Item(samples[2])]
    batch = collate(items)
    b, a = 3, max(s.num_agents for s in samples[:3])
    s, h, f = RASTER_SIZE, samples[0].history.shape[1], samples[0].future.shape[1]
    expect = {
        "raster_map": (torch.uint8, (b, 11, s, s)),
        "raster_velocity": (torch.int16, (b, 6, s, s)),
        "agent_mask": (torch.bool, (b, a)),
        "type": (torch.int8, (b, a)),
        "current": (torch.float32, (b, a, 8)),
        "history": (torch.float32, (b, a, h, 5)),
        "history_valid": (torch.bool, (b, a, h)),
        "future": (torch.float32, (b, a, f, 3)),
        "future_local": (torch.float32, (b, a, f, 3)),
        "future_valid": (torch.bool, (b, a, f)),
        "is_sdc": (torch.bool, (b, a)),
        "is_predict": (torch.bool, (b, a)),
        "is_interest": (torch.bool, (b, a)),
        "difficulty": (torch.int8, (b, a)),
        "track_index": (torch.int32, (b, a)),
        "id": (torch.int32, (b, a)),
        "origin": (torch.float64, (b, 2)),
        "raster_angle": (torch.float64, (b,)),
        "target": (torch.int64, (b,)),
        "stream": (torch.int64, (b, 3)),
    }
    for name, (dtype, shape) in expect.items():
        value = getattr(batch, name)
        assert value.dtype == dtype and tuple(value.shape) == shape, name
    assert batch.scenario_id == [x.scenario_id for x in samples[:3]] and len(batch) == 3
    for i, sample in enumerate(samples[:3]):
        n = sample.num_agents
        assert batch.agent_mask[i].sum() == n and batch.agent_mask[i, :n].all()
        for name in (
            "type",
            "current",
            "history",
            "history_valid",
            "future",
            "future_valid",
            "is_sdc",
            "is_predict",
            "is_interest",
            "difficulty",
            "track_index",
            "id",
        ):
            got = getattr(batch, name)[i].numpy()
            np.testing.assert_array_equal(got[:n], getattr(sample, name), err_msg=name)
            pad = got[n:]
            assert (pad == (-1 if name in ("id", "track_index") else 0)).all(), name
        np.testing.assert_array_equal(batch.future_local[i, :n].numpy(), sample.future_local)
        np.testing.assert_array_equal(batch.raster_map[i].numpy(), sample.raster_map)
        np.testing.assert_array_equal(batch.raster_velocity[i].numpy(), sample.raster_velocity)
        np.testing.assert_array_equal(batch.origin[i].numpy(), np.array(sample.meta["origin"]))
    assert batch.target.tolist() == [-1, -1, -1]
    assert batch.stream.tolist()[1] == [0, 1, 5]


def test_agent_view_targets_predicted_agents(samples):
    from kraken.data import collate, items_from_sample

    items = items_from_sample(samples[0], "agent")
    assert [it.target for it in items] == list(np.flatnonzero(samples[0].is_predict))
    batch = collate(items)
    assert batch.is_predict[range(len(items)), batch.target].all()
    assert all(it.sample is samples[0] for it in items)  # one decoded scene, shared
    assert [it.target for it in items_from_sample(samples[0], "scene")] == [-1]


def test_testing_split_has_no_future_and_cannot_mix():
    from kraken.data import Item, collate

    testing = make_samples(2, split="testing")
    batch = collate([Item(s) for s in testing])
    assert batch.future is None and batch.future_local is None and batch.future_valid is None
    assert batch.history.shape[2] == testing[0].history.shape[1]
    training = make_samples(1)
    with pytest.raises(ValueError, match="should agree on raster size, history and future"):
        collate([Item(testing[0]), Item(training[0])])
    with pytest.raises(ValueError, match="at least one item"):
        collate([])


def test_pin_memory_and_to(samples):
    import torch
    from torch.utils.data import DataLoader

    from kraken.data import Batch, Item, collate

    batch = collate([Item(s) for s in samples[:2]])
    moved = batch.to("cpu")
    assert isinstance(moved, Batch) and torch.equal(moved.raster_map, batch.raster_map)
    if torch.cuda.is_available():
        pinned = batch.pin_memory()
        assert pinned.raster_map.is_pinned() and pinned.scenario_id == batch.scenario_id
    # DataLoader(pin_memory=True) calls Batch.pin_memory (a warning and a no-op without a GPU).
    loader = DataLoader([Item(s) for s in samples[:4]], batch_size=2, collate_fn=collate, pin_memory=True)
    with pytest.warns(UserWarning) if not torch.cuda.is_available() else contextlib.nullcontext():
        batches = list(loader)
    assert [type(b) for b in batches] == [Batch, Batch]


def test_every_agent_array_of_the_contract_reaches_the_batch(samples):
    # kraken.format.sample.AGENT_ARRAYS is the one list of agent fields: a field added there
    # arrives in the batch with its stored dtype, each sample's values in its rows, then padding.
    from kraken.data import Item, collate
    from kraken.format.sample import AGENT_ARRAYS

    batch = collate([Item(s) for s in samples[:3]])
    for name, (dtype, _) in AGENT_ARRAYS.items():
        value = getattr(batch, name).numpy()
        assert value.dtype == dtype, name
        for i, sample in enumerate(samples[:3]):
            n = sample.num_agents
            np.testing.assert_array_equal(value[i, :n], getattr(sample, name), err_msg=name)
            assert (value[i, n:] == (-1 if name in ("track_index", "id") else 0)).all(), name
