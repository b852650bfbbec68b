"""Sparse rasters in batches: expanded on their device into exactly the dense path's tensors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.kraken.data.conftest import make_samples

pytestmark = pytest.mark.train


def _sparse(sample):
    """The sample as a sparse reader gives it: through its members, as a stream decodes them."""
    from kraken.format import decode_members, encode_members
    from kraken.format.sample import SparseRaster

    out = decode_members(encode_members(sample), sparse=True)
    direct = SparseRaster.from_dense(sample.raster_map, sample.raster_velocity)
    for name in ("map_index", "map_value", "velocity_index", "velocity_value"):
        np.testing.assert_array_equal(getattr(out.sparse_raster, name), getattr(direct, name))
    return out


def _edge_samples(base, size: int = 24, seed: int = 0):
    """Rasters a featurizer would not make but the contract allows: empty, full, random values,
    entries at the first and last flat index, negative and extreme velocities."""
    rng = np.random.default_rng(seed)
    shapes = {"raster_map": (11, size, size), "raster_velocity": (6, size, size)}
    empty = {k: np.zeros(v, np.uint8 if k == "raster_map" else np.int16) for k, v in shapes.items()}
    full = {
        "raster_map": rng.integers(1, 256, shapes["raster_map"]).astype(np.uint8),
        "raster_velocity": (
            rng.integers(1, 32767, shapes["raster_velocity"]) * rng.choice([-1, 1], shapes["raster_velocity"])
        ).astype(np.int16),
    }
    ends = {k: v.copy() for k, v in empty.items()}
    for v in ends.values():
        v.reshape(-1)[[0, -1]] = [7, -32768] if v.dtype == np.int16 else [7, 255]
    noisy = {
        "raster_map": (rng.random(shapes["raster_map"]) < 0.3) * rng.integers(0, 256, shapes["raster_map"]),
        "raster_velocity": (rng.random(shapes["raster_velocity"]) < 0.05)
        * rng.integers(-32768, 32768, shapes["raster_velocity"]),
    }
    noisy = {
        "raster_map": noisy["raster_map"].astype(np.uint8),
        "raster_velocity": noisy["raster_velocity"].astype(np.int16),
    }
    meta = {**base.meta, "raster_size": size}  # the meta's geometry must match the rasters
    return [dataclasses.replace(base, meta=meta, **r) for r in (empty, full, ends, noisy)]


def _assert_expands_to_dense(dense_samples):
    import torch

    from kraken.data import Item, collate

    dense = collate([Item(s) for s in dense_samples])
    sparse = collate([Item(_sparse(s)) for s in dense_samples])
    assert sparse.raster_map is None and sparse.raster is not None
    for how, (m, v) in {
        "numpy": sparse.rasters(),
        "numpy reused": sparse.rasters(reuse=True),
        "torch ops": sparse.raster._expand_torch(),
        "dense()": sparse.dense().rasters(),
    }.items():
        assert m.dtype == torch.uint8 and v.dtype == torch.int16, how
        assert m.is_contiguous() and v.is_contiguous(), how
        assert torch.equal(m, dense.raster_map) and torch.equal(v, dense.raster_velocity), how
    rest = sparse.dense().tensors()
    for name, value in dense.tensors().items():
        assert torch.equal(rest[name], value), name


def test_expansion_is_bit_identical_on_synthetic_scenes(samples):
    _assert_expands_to_dense(samples[:5])


def test_expansion_is_bit_identical_on_edge_case_rasters(samples):
    _assert_expands_to_dense(_edge_samples(samples[0]))
    _assert_expands_to_dense(_edge_samples(samples[1], size=7, seed=3))  # 11 * 49 is no multiple of 8


def test_expansion_is_bit_identical_on_the_real_fixture(womd_fixture_path, samples):
    from kraken.features import sample_from_scene
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.tfrecord import read_records

    real = [
        sample_from_scene(scene_from_scenario_bytes(r.data), source="real", record=r.index)
        for r in read_records(str(womd_fixture_path))
    ]  # 400 px, the pipeline's default
    _assert_expands_to_dense(real + real)
    sparse = _sparse(real[0]).sparse_raster
    # ~0.26 MB of entries against 3.7 MB of dense planes.
    assert sparse.nbytes < 0.1 * (real[0].raster_map.nbytes + real[0].raster_velocity.nbytes)


def test_reused_buffers_never_overwrite_a_raster_still_held(samples):
    import torch

    from kraken.data import Item, collate

    batches = [collate([Item(_sparse(s)) for s in samples[k : k + 3]]) for k in range(0, 12, 3)]
    dense = [collate([Item(s) for s in samples[k : k + 3]]) for k in range(0, 12, 3)]
    held = batches[0].rasters(reuse=True)
    row = batches[1].rasters(reuse=True)[0][1]  # a view alone keeps its buffer in use
    for batch, want in zip(batches[2:] * 3, dense[2:] * 3):  # buffers come back and are cleared
        m, v = batch.rasters(reuse=True)
        assert torch.equal(m, want.raster_map) and torch.equal(v, want.raster_velocity)
        del m, v
    assert torch.equal(held[0], dense[0].raster_map) and torch.equal(held[1], dense[0].raster_velocity)
    assert torch.equal(row, dense[1].raster_map[1])


def test_collate_refuses_mixed_forms_and_sizes(samples):
    from kraken.data import Item, collate

    with pytest.raises(ValueError, match="all have sparse, all dense or all no rasters"):
        collate([Item(samples[0]), Item(_sparse(samples[1]))])
    small = make_samples(1)[0]
    other = dataclasses.replace(
        small,
        raster_map=small.raster_map[:, :32, :32].copy(),
        raster_velocity=small.raster_velocity[:, :32, :32].copy(),
        meta={**small.meta, "raster_size": 32},
    )
    with pytest.raises(ValueError, match="one raster geometry: .* has 32 px x 0.75 m/px"):
        collate([Item(_sparse(samples[0])), Item(_sparse(other))])
    # The same size at another resolution, or rotated: as different to a model.
    for change in ({"raster_resolution": 0.5}, {"raster_rotate_to_sdc": True}):
        other = dataclasses.replace(small, meta={**small.meta, **change})
        with pytest.raises(ValueError, match="one raster geometry"):
            collate([Item(samples[0]), Item(other)])


def test_sparse_batch_keeps_its_form_through_to_and_pin_memory(samples):
    import torch
    from torch.utils.data import DataLoader

    from kraken.data import Batch, Item, collate

    batch = collate([Item(_sparse(s)) for s in samples[:2]])
    moved = batch.to("cpu")
    assert moved.raster is not None and moved.raster_map is None
    assert torch.equal(moved.rasters()[0], batch.dense().raster_map)
    dense = collate([Item(s) for s in samples[:2]])
    assert batch.raster.nbytes < (dense.raster_map.nbytes + dense.raster_velocity.nbytes) / 2
    assert batch.nbytes == dense.nbytes - dense.raster_map.nbytes - dense.raster_velocity.nbytes + batch.raster.nbytes
    if torch.cuda.is_available():
        pinned = batch.pin_memory()
        assert pinned.raster.map_index.is_pinned()
        on_gpu = pinned.to("cuda", non_blocking=True)
        assert on_gpu.raster.device.type == "cuda" and on_gpu.raster.map_offsets.device.type == "cpu"
        m, v = on_gpu.rasters()
        assert m.device.type == "cuda" and torch.equal(m.cpu(), batch.dense().raster_map)
        assert torch.equal(v.cpu(), batch.dense().raster_velocity)
    loader = DataLoader([Item(_sparse(s)) for s in samples[:4]], batch_size=2, collate_fn=collate, pin_memory=True)
    with pytest.warns(UserWarning) if not torch.cuda.is_available() else _no_warning():
        got = list(loader)
    assert [type(b) for b in got] == [Batch, Batch] and all(b.raster is not None for b in got)


def _no_warning():
    import contextlib

    return contextlib.nullcontext()


def test_stream_sparse_and_dense_give_the_same_batches_through_two_workers(shard_dir):
    import torch
    from torch.utils.data import DataLoader

    from kraken.data import ShardStream, collate

    got = {}
    for rasters in ("sparse", "dense"):
        ds = ShardStream(str(shard_dir / "manifest.json"), rasters=rasters, seed=3, shuffle_buffer=4)
        loader = DataLoader(ds, batch_size=3, num_workers=2, collate_fn=collate)
        got[rasters] = [b.dense() for b in loader]
        assert all((b.raster is not None) == (rasters == "sparse") for b in loader)
    assert len(got["sparse"]) == len(got["dense"]) > 1
    for a, b in zip(got["sparse"], got["dense"]):
        assert a.scenario_id == b.scenario_id
        ta, tb = a.tensors(), b.tensors()
        assert set(ta) == set(tb)
        for name in ta:
            assert torch.equal(ta[name], tb[name]), name
    with pytest.raises(ValueError, match="rasters should be one of"):
        ShardStream(str(shard_dir / "manifest.json"), rasters="packed")


def test_model_input_step_expands_a_sparse_batch(samples):
    import torch

    from kraken.data import Item, collate
    from kraken.model.inputs import batch_raster_features, raster_features

    dense = collate([Item(s) for s in samples[:3]])
    sparse = collate([Item(_sparse(s)) for s in samples[:3]])
    want = raster_features(dense.raster_map, dense.raster_velocity)
    assert torch.equal(batch_raster_features(sparse), want)
    assert torch.equal(batch_raster_features(dense), want)
