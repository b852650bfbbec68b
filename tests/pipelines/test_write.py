"""Shard writers: fixed tar headers, keys required, shards written in input order, atomically."""

from __future__ import annotations

import json
import tarfile

import pytest

from pipelines.decode import EncodedSample
from pipelines.stats import empty_stats
from pipelines.write import TarShardWriter, complete_shards, write_shard

pytestmark = pytest.mark.etl


def test_tar_headers_are_fixed_and_bytes_reproducible(tmp_path):
    for name in ("a.tar", "b.tar"):
        with TarShardWriter(str(tmp_path / name)) as tar:
            tar.write("k1", {"meta.json": b"{}", "agents.ktb": b"xyz"})
            tar.write("k2", {"meta.json": b"{}"})
    assert (tmp_path / "a.tar").read_bytes() == (tmp_path / "b.tar").read_bytes()
    with tarfile.open(tmp_path / "a.tar") as tar:
        members = tar.getmembers()
    assert [m.name for m in members] == ["k1.agents.ktb", "k1.meta.json", "k2.meta.json"]
    assert {(m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode) for m in members} == {(0, 0, 0, "", "", 0o644)}


def test_tar_writer_refuses_samples_without_key(tmp_path):
    with TarShardWriter(str(tmp_path / "a.tar")) as tar:
        with pytest.raises(ValueError, match="non-empty key"):
            tar.write("", {"meta.json": b"{}"})


def _sample(key, record):
    stats = empty_stats()
    stats["scenes"] = 1
    return EncodedSample(key, 0, record, {"meta.json": json.dumps({"k": key}).encode()}, stats, None)


def test_a_shard_is_written_in_input_order_and_committed_by_its_summary(tmp_path):
    dead = {"source": "/x", "record": 2, "kind": "bad_crc", "message": "m", "stage": "read", "scenario_id": None,
            "field": "data"}
    summary = write_shard(str(tmp_path), "training", ("wds",), {}, 3, [_sample("b", 0), dead, _sample("a", 1)], 3)
    assert summary["name"] == "training-000003" and summary["scenes"] == 2 and summary["keys"] == ["b", "a"]
    assert summary["dead_letter"] == [dead] and summary["stats"]["errors_by_kind"] == {"bad_crc": 1}
    assert [f["path"] for f in summary["files"]] == ["training-000003.tar"]
    assert complete_shards(str(tmp_path), "training") == {3: str(tmp_path / "shards" / "training-000003.summary.json")}
    assert json.loads((tmp_path / "shards" / "training-000003.summary.json").read_text()) == summary
    with tarfile.open(tmp_path / "shards" / "training-000003.tar") as tar:
        assert [m.name for m in tar.getmembers()] == ["b.meta.json", "a.meta.json"]
    assert sorted(p.name for p in (tmp_path / "shards").iterdir() if not p.name.startswith(".")) == [
        "training-000003.summary.json", "training-000003.tar"]
    assert not list((tmp_path / "shards" / ".staging").iterdir())


def test_a_shard_whose_records_all_failed_has_only_a_summary(tmp_path):
    dead = {"source": "/x", "record": 0, "kind": "empty", "message": "m", "stage": "decode", "scenario_id": "s",
            "field": None}
    summary = write_shard(str(tmp_path), "training", ("wds", "zarr"), {}, 0, [dead], 1)
    assert summary["scenes"] == 0 and summary["files"] == []
    assert sorted(p.name for p in (tmp_path / "shards").iterdir() if not p.name.startswith(".")) == [
        "training-000000.summary.json"]


def test_unknown_formats_are_refused(tmp_path):
    with pytest.raises(ValueError, match="formats should be"):
        write_shard(str(tmp_path), "training", ("parquet",), {}, 0, [], 0)
