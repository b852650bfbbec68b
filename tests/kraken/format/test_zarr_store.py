"""Zarr shards: the same samples as the WebDataset members, in zarr 2 / numpy 1.23 and zarr 3 / numpy 2."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from kraken.errors import FormatError
from kraken.features import sample_from_scene
from kraken.format import MEMBER_SUFFIXES, SparseRaster, decode_members, encode_members, zarr_store
from kraken.format.digest import sha256_file, tree_files
from kraken.format.sample import AGENT_ARRAYS
from kraken.format.zarr_store import ARRAYS, ZarrShard, write_zarr_shard
from kraken.scene import Ragged
from kraken.synth import generate_scene
from tests.helpers import assert_scenes_equal, make_scene

REPO_ROOT = Path(__file__).resolve().parents[3]


def _samples(n=4):
    return [sample_from_scene(generate_scene(3, "training", 0, i), source="s.tfrecord", record=i) for i in range(n)] + [
        sample_from_scene(make_scene())
    ]


def test_zarr_shard_round_trip_matches_members(tmp_path):
    samples = _samples()
    path = tmp_path / "training-000000.zarr"
    files = write_zarr_shard(str(path), iter(samples), {"split": "training"})
    assert not (tmp_path / "training-000000.zarr.partial").exists()
    # What the writer lists (the shard summary's entries) is the store on disk, file by file.
    assert files == [
        {"path": rel, "bytes": os.path.getsize(full), "sha256": sha256_file(full)}
        for rel, full in tree_files(str(path))
    ]
    shard = ZarrShard(str(path))
    assert len(shard) == len(samples) and shard.attrs["split"] == "training"
    for i, sample in enumerate(samples):
        assert_scenes_equal(shard[i], sample)
        assert_scenes_equal(shard[i], decode_members(encode_members(sample)))
    assert shard.index_of(samples[2].scenario_id) == 2
    assert_scenes_equal(shard[-1], samples[-1])
    with pytest.raises(KeyError):
        shard.index_of("nope")
    with pytest.raises(IndexError):
        shard[len(samples)]


def test_zarr_refuses_unknown_version_and_missing_store(tmp_path):
    path = tmp_path / "s.zarr"
    write_zarr_shard(str(path), _samples(1))
    attrs_file = path / ".zattrs"
    attrs = json.loads(attrs_file.read_text())
    attrs["kraken_contract_version"] = 99
    attrs_file.write_text(json.dumps(attrs))
    with pytest.raises(FormatError, match="contract version 99"):
        ZarrShard(str(path))
    with pytest.raises(FormatError, match="no Zarr shard"):
        ZarrShard(str(tmp_path / "absent.zarr"))


def test_writing_twice_gives_the_same_bytes(tmp_path):
    samples = _samples(2)
    for name in ("a.zarr", "b.zarr"):
        write_zarr_shard(str(tmp_path / name), samples)
    files = sorted(p.relative_to(tmp_path / "a.zarr") for p in (tmp_path / "a.zarr").rglob("*") if p.is_file())
    assert files
    for f in files:
        assert (tmp_path / "a.zarr" / f).read_bytes() == (tmp_path / "b.zarr" / f).read_bytes(), f


WRITE_IN_ETL = """
import sys, numpy as np
from pathlib import Path
from kraken.features import sample_from_scene
from kraken.format import encode_members
from kraken.format.zarr_store import write_zarr_shard
from kraken.synth import generate_scene
out = Path(sys.argv[1])
samples = [sample_from_scene(generate_scene(5, "training", 0, i)) for i in range(3)]
for s in samples:
    for suffix, data in encode_members(s).items():
        (out / f"{s.scenario_id}.{suffix}").write_bytes(data)
    np.save(out / f"{s.scenario_id}.future.npy", s.future, allow_pickle=False)
    np.save(out / f"{s.scenario_id}.raster_map.npy", s.raster_map, allow_pickle=False)
write_zarr_shard(str(out / "shard.zarr"), samples)
print(np.__version__)
"""


@pytest.mark.train
def test_samples_written_in_the_etl_env_read_identically_here(tmp_path):
    etl_python = REPO_ROOT / ".venv-etl" / "bin" / "python"
    if not etl_python.exists():
        pytest.skip(f"{etl_python} is absent: build it with `make setup-etl` to run this cross-environment check")
    done = subprocess.run(
        [str(etl_python), "-c", WRITE_IN_ETL, str(tmp_path)], cwd=REPO_ROOT, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().startswith("1.23"), done.stdout
    shard = ZarrShard(str(tmp_path / "shard.zarr"))
    assert int(np.__version__.split(".")[0]) >= 2
    for i, sid in enumerate(shard.scenario_ids):
        members = {s: (tmp_path / f"{sid}.{s}").read_bytes() for s in MEMBER_SUFFIXES}
        from_wds = decode_members(members)
        assert_scenes_equal(shard[i], from_wds)
        np.testing.assert_array_equal(from_wds.future, np.load(tmp_path / f"{sid}.future.npy", allow_pickle=False))
        np.testing.assert_array_equal(
            from_wds.raster_map, np.load(tmp_path / f"{sid}.raster_map.npy", allow_pickle=False)
        )


def sample_from_plain_zarr(group, i: int) -> dict:
    """Sample i's agent arrays, sparse raster and vector map read with zarr alone, as a user
    would (docs/FORMAT.md, "Zarr"): rows cut to the counts, trajectories field-major."""
    a = int(group["num_agents"][i])
    out = {name: group[name][i, :a] for name in AGENT_ARRAYS if name not in ("history", "future")}
    out["history"] = group["history"][i, :a].transpose(0, 2, 1)
    out["future"] = group["future"][i, :a].transpose(0, 2, 1)
    k, v = int(group["raster_map_count"][i]), int(group["raster_velocity_count"][i])
    out.update(
        map_index=group["raster_map_index"][i, :k],
        map_value=group["raster_map_value"][i, :k],
        velocity_index=group["raster_velocity_index"][i, :v],
        velocity_value=group["raster_velocity_value"][i, :v],
    )
    m = int(group["map_feature_count"][i])
    counts = group["map_point_count"][i, :m]
    out["points"] = group["map_points"][i][:, : counts.sum()].T
    out["map_id"], out["map_type"] = group["map_id"][i, :m], group["map_type"][i, :m]
    return out


def check_plain_read(group, samples) -> None:
    for i, sample in enumerate(samples):
        got = sample_from_plain_zarr(group, i)
        for name in AGENT_ARRAYS:
            want = getattr(sample, name)
            assert got[name].dtype == want.dtype, name
            np.testing.assert_array_equal(got[name], want, err_msg=f"{sample.scenario_id} {name}")
        sparse = sample.sparse_raster or SparseRaster.from_dense(sample.raster_map, sample.raster_velocity)
        for name in ("map_index", "map_value", "velocity_index", "velocity_value"):
            np.testing.assert_array_equal(got[name], getattr(sparse, name), err_msg=name)
        np.testing.assert_array_equal(got["points"], sample.roadgraph.points.values)
        np.testing.assert_array_equal(got["map_id"], sample.roadgraph.id)


def test_plain_zarr_reads_every_value_of_the_samples(tmp_path):
    import zarr

    samples = _samples(3)
    path = tmp_path / "s.zarr"
    write_zarr_shard(str(path), samples)
    group = zarr.open_group(str(path), mode="r")
    check_plain_read(group, samples)
    assert group["history"].attrs["_ARRAY_DIMENSIONS"] == ["sample", "agent", "history_field", "history_step"]
    assert list(group["history_field"][:]) == ["x", "y", "heading", "vx", "vy"]
    assert list(group["scenario_id"][:]) == [s.scenario_id for s in samples]


def _rewrite(group, name: str, chunks: tuple, compressor) -> None:
    """Array `name` again with zarr's own API: other chunks, another compressor, no filters."""
    data, attrs = np.asarray(group[name][:]), dict(group[name].attrs)
    del group[name]
    import zarr

    if int(zarr.__version__.split(".")[0]) >= 3:
        array = group.create_array(
            name, shape=data.shape, dtype=data.dtype, chunks=chunks, compressors=compressor, fill_value=0
        )
    else:
        array = group.create_dataset(
            name, shape=data.shape, dtype=data.dtype, chunks=chunks, compressor=compressor, fill_value=0
        )
    array[...] = data
    array.attrs.update(attrs)


def test_a_store_rechunked_and_recompressed_by_zarr_reads_the_same(tmp_path):
    import shutil

    import numcodecs
    import zarr

    samples = _samples(4)
    path = tmp_path / "s.zarr"
    write_zarr_shard(str(path), samples)
    other = tmp_path / "other.zarr"
    shutil.copytree(path, other)
    group = zarr.open_group(str(other), mode="r+")
    for name in ("history", "future", "raster_map_index", "map_points", "map_entry_lanes", "num_agents"):
        shape = group[name].shape
        _rewrite(
            group,
            name,
            (3, *shape[1:-1], max(1, shape[-1] // 2)) if len(shape) > 1 else (2,),
            numcodecs.Blosc(cname="lz4", clevel=5),
        )
    for name in ("current", "is_predict"):
        _rewrite(group, name, (1, *group[name].shape[1:]), numcodecs.GZip(level=1))  # one a sample: read here
    zarr.consolidate_metadata(str(other))
    shard, again = ZarrShard(str(path)), ZarrShard(str(other))
    assert not again._rows["history"].fast and again._rows["current"].fast
    for i, sample in enumerate(samples):
        assert_scenes_equal(again[i], sample)
        assert_scenes_equal(again.sample(i, sparse=True), shard.sample(i, sparse=True))
    check_plain_read(zarr.open_group(str(other), mode="r"), samples)
    if importlib.util.find_spec("torch") is not None:
        from kraken.data import ZarrScenes

        scenes = ZarrScenes([str(other)], rasters="dense")
        for i, sample in enumerate(samples):
            assert_scenes_equal(scenes[i].sample, sample)
    np.testing.assert_array_equal(again.agent_array("type"), np.concatenate([s.type for s in samples]))
    assert again.agent_offsets.tolist() == np.cumsum([0] + [s.num_agents for s in samples]).tolist()


def test_damaged_chunks_are_named(tmp_path):
    samples = _samples(2)
    path = tmp_path / "s.zarr"
    write_zarr_shard(str(path), samples)
    chunk = path / "history" / "1.0.0.0"
    data = chunk.read_bytes()
    chunk.write_bytes(data[: len(data) - 10])
    shard = ZarrShard(str(path))
    shard[0]  # the first sample's chunk is intact
    with pytest.raises(Exception, match="history/1.0.0.0|zstd|Zstd|frame"):
        shard[1]
    chunk.unlink()  # zarr reads a missing chunk as fill value: the sample reads with zeros there
    assert not ZarrShard(str(path))[1].history.any()
    (path / "map_points" / "0.0.0").write_bytes(b"not zstd")
    with pytest.raises(Exception, match="map_points|zstd|Zstd|frame"):
        ZarrShard(str(path))[0]


def test_stores_of_contract_v2_are_refused(tmp_path):
    path = tmp_path / "old.zarr"
    write_zarr_shard(str(path), _samples(1))
    attrs = json.loads((path / ".zattrs").read_text())
    (path / ".zattrs").write_text(json.dumps({**attrs, "kraken_contract_version": 2}))
    with pytest.raises(FormatError, match="contract version 2 is not supported.*re-run the pipeline"):
        ZarrShard(str(path))


def test_a_store_of_a_split_without_a_future_reads_the_same(tmp_path):
    """Testing-split samples: no future arrays in the store, and none in the samples read."""
    import zarr

    samples = [sample_from_scene(generate_scene(7, "testing", 0, i), split="testing") for i in range(3)]
    assert all(s.future is None for s in samples)
    path = tmp_path / "testing-000000.zarr"
    write_zarr_shard(str(path), samples, {"split": "testing"})
    assert not (path / "future").exists() and not (path / "future_valid").exists()
    shard = ZarrShard(str(path))
    for i, sample in enumerate(samples):
        assert_scenes_equal(shard[i], sample)
        assert shard[i].future is None and shard.sample(i, sparse=True).future_valid is None
    assert zarr.open_group(str(path), mode="r")["history"].shape[0] == 3


@pytest.mark.parametrize("spec", [s for s in ARRAYS if s.filters], ids=lambda s: s.name)
def test_the_writers_filters_encode_as_numcodecs_does(spec):
    """The writer does its filters itself; a zarr reader decodes with numcodecs, so the bytes
    must be numcodecs' own (rounding halves, signed zeros and wrapping differences included)."""
    numcodecs = pytest.importorskip("numcodecs")
    dtype = np.dtype(spec.dtype)
    rng = np.random.default_rng(7)
    if dtype.kind == "f":
        edges = [0.0, -0.0, 0.005, -0.005, 0.015, 2.675, 1e5, -1e5, 3.14159, -np.pi]
        values = np.concatenate([edges, rng.normal(0, 300, 500)]).astype(dtype)
    else:
        info = np.iinfo(dtype)
        values = np.concatenate([[0, info.min, info.max, -1, 1], rng.integers(-(2**20), 2**20, 500)]).astype(dtype)
    for data in (values, values[:1], values[:2].reshape(1, 2)):
        ours = zarr_store._encode_chunk(data, [zarr_store._encoder(f) for f in spec.filters] + [bytes])
        theirs = np.ascontiguousarray(data)
        for config in spec.filters:
            theirs = numcodecs.get_codec(dict(config)).encode(theirs)
        assert ours == np.asarray(theirs).tobytes()


def test_a_value_the_stored_integers_cannot_hold_is_refused_by_name(tmp_path):
    sample = _samples(1)[0]
    far = sample.roadgraph.points.values.copy()
    far[0, 0] = 2.2e7  # 2.2e9 cm: beyond int32, where the featurizer's bound keeps real scenes
    roadgraph = dataclasses.replace(sample.roadgraph, points=Ragged(sample.roadgraph.points.offsets, far))
    with pytest.raises(FormatError, match=r"map_points, chunk 0\.0\.0: a value beyond int32"):
        write_zarr_shard(str(tmp_path / "s.zarr"), [dataclasses.replace(sample, roadgraph=roadgraph)])
    assert not (tmp_path / "s.zarr").exists()


def _featurized(scenes, rasters, vectors, split):
    from kraken.features import ContentsConfig, FeaturizeConfig

    config = FeaturizeConfig(contents=ContentsConfig(rasters=rasters, vectors=vectors))
    return [sample_from_scene(scene, config, split=split) for scene in scenes]


def _same_store_from_samples_and_members(tmp_path, samples):
    # The pipeline hands the store the featurized Samples (made sparse); a reader of the tar
    # gets their decoded members: the two must give the same store, byte for byte.
    (tmp_path / "a").mkdir(exist_ok=True)
    (tmp_path / "b").mkdir(exist_ok=True)
    from_samples = write_zarr_shard(str(tmp_path / "a" / "x.zarr"), [s.sparse() for s in samples])
    from_members = write_zarr_shard(str(tmp_path / "b" / "x.zarr"), [encode_members(s) for s in samples])
    assert from_samples == from_members


@pytest.mark.parametrize("rasters, vectors", [(True, True), (True, False), (False, True)])
@pytest.mark.parametrize("seed, split", [(11, "training"), (12, "validation"), (13, "testing")])
def test_a_store_of_featurized_samples_is_the_store_of_their_members(tmp_path, seed, split, rasters, vectors):
    scenes = [generate_scene(seed, split, 0, i) for i in range(3)]
    _same_store_from_samples_and_members(tmp_path, _featurized(scenes, rasters, vectors, split))


def test_the_real_records_store_is_the_same_from_its_sample_and_its_members(tmp_path, womd_fixture_path):
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.tfrecord import read_records

    scene = scene_from_scenario_bytes(next(read_records(str(womd_fixture_path))).data)
    for rasters, vectors in ((True, True), (False, True)):
        _same_store_from_samples_and_members(tmp_path, _featurized([scene], rasters, vectors, "training"))


def test_a_store_of_samples_from_tf_example_input_is_the_store_of_their_members(tmp_path):
    from kraken.features import FeaturizeConfig
    from kraken.synth.tf_example import tf_example_bytes_from_scene
    from kraken.womd.records import absent_channels, absent_map_fields, scene_from_record

    scenes = [generate_scene(14, "training", 0, i) for i in range(2)]
    samples = [
        sample_from_scene(
            scene_from_record(tf_example_bytes_from_scene(scene), "tf_example"),
            FeaturizeConfig(),
            split="training",
            input_format="tf_example",
            absent_channels=absent_channels("tf_example"),
            absent_map_fields=absent_map_fields("tf_example"),
        )
        for scene in scenes
    ]
    # The same scene twice in one store, too.
    _same_store_from_samples_and_members(tmp_path, [*samples, samples[0]])
