"""Zarr shards: the same samples as the WebDataset members, in zarr 2 / numpy 1.23 and zarr 3 / numpy 2."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from kraken.errors import FormatError
from kraken.features import sample_from_scene
from kraken.format import MEMBER_SUFFIXES, decode_members, encode_members
from kraken.format.zarr_store import ZarrShard, write_zarr_shard
from kraken.synth import generate_scene
from tests.helpers import assert_scenes_equal, make_scene

REPO_ROOT = Path(__file__).resolve().parents[3]


def _samples(n=4):
    return [sample_from_scene(generate_scene(3, "training", 0, i), source="s.tfrecord", record=i) for i in range(n)] + [
        sample_from_scene(make_scene())]


def test_zarr_shard_round_trip_matches_members(tmp_path):
    samples = _samples()
    path = tmp_path / "training-000000.zarr"
    assert write_zarr_shard(str(path), iter(samples), {"split": "training"}) == len(samples)
    assert not (tmp_path / "training-000000.zarr.partial").exists()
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
    done = subprocess.run([str(etl_python), "-c", WRITE_IN_ETL, str(tmp_path)], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().startswith("1.23"), done.stdout
    shard = ZarrShard(str(tmp_path / "shard.zarr"))
    assert int(np.__version__.split(".")[0]) >= 2
    for i, sid in enumerate(shard.scenario_ids):
        members = {s: (tmp_path / f"{sid}.{s}").read_bytes() for s in MEMBER_SUFFIXES}
        from_wds = decode_members(members)
        assert_scenes_equal(shard[i], from_wds)
        np.testing.assert_array_equal(from_wds.future, np.load(tmp_path / f"{sid}.future.npy", allow_pickle=False))
        np.testing.assert_array_equal(from_wds.raster_map, np.load(tmp_path / f"{sid}.raster_map.npy", allow_pickle=False))


def test_a_store_holds_the_tar_members_and_reads_them_in_any_chunk_layout(tmp_path):
    """The store's bundles are the tar members byte for byte; rechunked or compressed by another
    tool, the store reads the same (ranged reads across chunks, or zarr's own reading)."""
    import shutil

    import zarr

    from kraken.format.zarr_store import BUNDLE_ARRAYS, _create

    samples = _samples(3)
    path = tmp_path / "s.zarr"
    write_zarr_shard(str(path), samples)
    shard = ZarrShard(str(path))
    assert [b.chunk for b in shard._bundles] == [b.length for b in shard._bundles]  # one chunk, no padding
    for i, sample in enumerate(samples):
        assert shard.members(i) == encode_members(sample)
        sparse = shard.sample(i, sparse=True)
        assert sparse.raster_map is None and sparse.sparse_raster is not None
        assert_scenes_equal(sparse.dense(), sample)
    from kraken.format.members import stored_agents

    for name in ("type", "is_predict", "is_interest", "history_q", "future_dxy"):  # index arrays, then bundles
        np.testing.assert_array_equal(shard.stored_agent_array(name),
                                      np.concatenate([stored_agents(s)[name] for s in samples]), err_msg=name)
    offsets = shard.agent_offsets
    assert offsets.tolist() == np.cumsum([0] + [s.num_agents for s in samples]).tolist()
    for compress, chunk in ((False, 1000), (True, 777)):
        other = tmp_path / f"other-{compress}.zarr"
        shutil.copytree(path, other)
        group = zarr.open_group(str(other), mode="r+")
        for name in BUNDLE_ARRAYS:
            data = np.asarray(group[name][:])
            shutil.rmtree(other / name)
            _create(group, name, data, (chunk,), compress=compress)
        again = ZarrShard(str(other))
        assert [b.chunk for b in again._bundles] == [None if compress else chunk] * len(BUNDLE_ARRAYS)
        for i, sample in enumerate(samples):
            assert again.members(i) == shard.members(i)
            assert_scenes_equal(again[i], sample)


def test_damaged_bundle_chunks_are_named(tmp_path):
    samples = _samples(2)
    path = tmp_path / "s.zarr"
    write_zarr_shard(str(path), samples)
    chunk = path / "raster_ktb" / "0"
    data = chunk.read_bytes()
    chunk.write_bytes(data[: len(data) - 10])
    shard = ZarrShard(str(path))
    shard[0]  # the first sample's bundle is intact
    with pytest.raises(FormatError, match=r"raster_ktb/0: chunk is .* shorter"):
        shard[-1]
    chunk.write_bytes(b"\0" * len(data))
    with pytest.raises(FormatError, match=r"s.zarr\[0\] .*raster.ktb: not a KTB1 bundle"):
        ZarrShard(str(path))[0]
    chunk.unlink()  # zarr reads a missing chunk as fill value: the same error, not a crash
    with pytest.raises(FormatError, match="not a KTB1 bundle"):
        ZarrShard(str(path))[-1]


def test_stores_of_contract_v2_are_refused(tmp_path):
    path = tmp_path / "old.zarr"
    write_zarr_shard(str(path), _samples(1))
    attrs = json.loads((path / ".zattrs").read_text())
    (path / ".zattrs").write_text(json.dumps({**attrs, "kraken_contract_version": 2}))
    with pytest.raises(FormatError, match="contract version 2 is not supported.*re-run the pipeline"):
        ZarrShard(str(path))
