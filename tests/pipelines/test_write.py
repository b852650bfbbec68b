"""write_shard: shards written in input order, atomically (the tar writer itself: tests/kraken/format/test_tar.py)."""

from __future__ import annotations

import json
import tarfile

import pytest

from kraken.format.manifest import compact_summary
from pipelines.featurize import EncodedSample
from pipelines.stats import empty_stats
from pipelines.write import complete_shards, write_shard

pytestmark = pytest.mark.etl


def _sample(key, record):
    stats = empty_stats()
    stats["scenes"] = 1
    return EncodedSample(key, 0, record, {"meta.json": json.dumps({"k": key}).encode()}, stats, None)


def test_a_shard_is_written_in_input_order_and_committed_by_its_summary(tmp_path):
    dead = {
        "source": "/x",
        "record": 2,
        "kind": "bad_crc",
        "message": "m",
        "stage": "read",
        "scenario_id": None,
        "field": "data",
    }
    summary = write_shard(str(tmp_path), "training", ("wds",), {}, 3, [_sample("b", 0), dead, _sample("a", 1)])
    assert summary["name"] == "training-000003" and summary["scenes"] == 2 and summary["keys"] == ["b", "a"]
    assert summary["dead_letter"] == [dead] and summary["stats"]["errors_by_kind"] == {"bad_crc": 1}
    assert [f["path"] for f in summary["files"]] == ["training-000003.tar"]
    assert complete_shards(str(tmp_path), "training") == {3: str(tmp_path / "shards" / "training-000003.summary.json")}
    assert json.loads((tmp_path / "shards" / "training-000003.summary.json").read_text()) == summary
    with tarfile.open(tmp_path / "shards" / "training-000003.tar") as tar:
        assert [m.name for m in tar.getmembers()] == ["b.meta.json", "a.meta.json"]
    assert sorted(p.name for p in (tmp_path / "shards").iterdir() if not p.name.startswith(".")) == [
        "training-000003.summary.json",
        "training-000003.tar",
    ]
    assert not list((tmp_path / "shards" / ".staging").iterdir())


def test_a_shard_whose_records_all_failed_has_only_a_summary(tmp_path):
    dead = {
        "source": "/x",
        "record": 0,
        "kind": "empty",
        "message": "m",
        "stage": "decode",
        "scenario_id": "s",
        "field": None,
    }
    summary = write_shard(str(tmp_path), "training", ("wds", "zarr"), {}, 0, [dead])
    assert summary["scenes"] == 0 and summary["files"] == []
    assert sorted(p.name for p in (tmp_path / "shards").iterdir() if not p.name.startswith(".")) == [
        "training-000000.summary.json"
    ]


def test_unknown_formats_are_refused(tmp_path):
    with pytest.raises(ValueError, match="formats should be"):
        write_shard(str(tmp_path), "training", ("parquet",), {}, 0, [])


def test_a_shard_summary_lists_its_store_as_the_manifest_does(tmp_path):
    from kraken.features import sample_from_scene
    from kraken.format import encode_members
    from kraken.format.digest import sha256_file, tree_sha256_of
    from kraken.synth import generate_scene

    items = []
    for i in range(3):
        sample = sample_from_scene(generate_scene(4, "training", 0, i), split="training").sparse()
        items.append(EncodedSample(sample.scenario_id, 0, i, encode_members(sample), empty_stats(), sample))
    summary = write_shard(str(tmp_path), "training", ("wds", "zarr"), {}, 0, items)
    shards = tmp_path / "shards"
    digest, files, size = tree_sha256_of(str(shards / "training-000000.zarr"))
    tar = shards / "training-000000.tar"
    assert summary["files"] == [
        {"path": "training-000000.tar", "bytes": tar.stat().st_size, "sha256": sha256_file(str(tar))},
        {"path": "training-000000.zarr", "bytes": size, "files": files, "tree_sha256": digest},
    ]
    assert files > 40 * 3  # every array's chunk of every sample, and the metadata
    assert compact_summary(summary)["files"] == summary["files"]  # what the manifest takes
