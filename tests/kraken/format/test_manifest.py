"""The OUTPUT layout: names, the manifest read back, a shard summary folded, the tree digest."""

from __future__ import annotations

import hashlib
import json

import pytest

from kraken.errors import FormatError
from kraken.format.digest import sha256_file, tree_files, tree_sha256, tree_sha256_of
from kraken.format.manifest import (
    compact_summary,
    dead_letter_sort_key,
    decode_manifest,
    encode_json,
    format_of,
    shard_file,
    shard_name,
    shard_paths,
    sorted_dead_letters,
)


def test_shard_names():
    assert shard_name("training", 12) == "training-000012"
    assert shard_name("validation", 123456) == "validation-123456"
    assert (format_of("training-000012.zarr"), format_of("training-000012.tar")) == ("zarr", "wds")


def _store(root):
    store = root / "training-000000.zarr"
    (store / "raster_ktb").mkdir(parents=True)
    (store / ".zattrs").write_bytes(b'{"a": 1}')
    (store / "raster_ktb" / "0").write_bytes(bytes(range(256)) * 3)
    (store / "raster_ktb" / ".zarray").write_bytes(b"{}")
    return store


def test_tree_digest_is_sha256_of_sorted_path_digest_lines(tmp_path):
    store = _store(tmp_path)
    paths = [
        "training-000000.zarr/.zattrs",
        "training-000000.zarr/raster_ktb/.zarray",
        "training-000000.zarr/raster_ktb/0",
    ]
    assert [rel for rel, _ in tree_files(str(store))] == paths
    lines = "".join(f"{p} {hashlib.sha256((tmp_path / p).read_bytes()).hexdigest()}\n" for p in paths)
    size = sum((tmp_path / p).stat().st_size for p in paths)
    assert tree_sha256_of(str(store)) == (hashlib.sha256(lines.encode()).hexdigest(), 3, size)
    assert tree_sha256_of(str(store) + "/")[0] == tree_sha256_of(str(store))[0]  # the path as given does not count
    (store / "raster_ktb" / "0").write_bytes(b"other")
    assert tree_sha256_of(str(store))[0] != hashlib.sha256(lines.encode()).hexdigest()


def test_compact_summary_folds_a_store_into_one_entry_by_the_tree_digest(tmp_path):
    store = _store(tmp_path)
    tar = tmp_path / "training-000000.tar"
    tar.write_bytes(b"t" * 10)
    files = [{"path": "training-000000.tar", "bytes": 10, "sha256": sha256_file(str(tar))}] + [
        {"path": rel, "bytes": 1, "sha256": sha256_file(full)} for rel, full in tree_files(str(store))
    ]
    summary = {"shard": 0, "name": "training-000000", "keys": ["a", "b", "c"], "files": files}
    folded = compact_summary(summary)
    assert "keys" not in folded and summary["keys"] == ["a", "b", "c"]  # the ids stay in the file
    assert folded["files"] == [
        files[0],
        {"path": "training-000000.zarr", "bytes": 3, "files": 3, "tree_sha256": tree_sha256_of(str(store))[0]},
    ]
    assert compact_summary(folded) == folded
    assert tree_sha256((f["path"], f["sha256"]) for f in reversed(files[1:])) == folded["files"][1]["tree_sha256"]


def _manifest(**changes) -> dict:
    shard = {
        "name": "training-000000",
        "scenes": 4,
        "files": [{"path": "training-000000.tar"}, {"path": "training-000000.zarr"}],
    }
    return {"kraken_manifest_version": 1, "files": {"shards": "shards/"}, "shards": [shard], **changes}


def test_manifest_reads_back_its_shards():
    manifest = decode_manifest(encode_json(_manifest()))
    assert shard_paths(manifest, "wds") == [("shards/training-000000.tar", 4)]
    assert shard_paths(manifest, "zarr") == [("shards/training-000000.zarr", 4)]
    assert shard_file(manifest["shards"][0], "zarr") == {"path": "training-000000.zarr"}
    assert shard_paths(_manifest(files={}), "wds") == [("shards/training-000000.tar", 4)]
    with pytest.raises(ValueError, match="fmt should be one of"):
        shard_paths(manifest, "tar")
    assert encode_json({"b": 1, "a": [1]}) == '{\n "a": [\n  1\n ],\n "b": 1\n}\n'


@pytest.mark.parametrize(
    "text,message",
    [
        ("{not json", "out/manifest.json: not JSON"),
        ("[1, 2]", "out/manifest.json: should be a JSON object"),
        (json.dumps(_manifest(kraken_manifest_version=2)), "kraken_manifest_version should be 1, got 2"),
        (json.dumps({"shards": []}), "kraken_manifest_version should be 1, got None"),
    ],
)
def test_a_bad_manifest_is_refused_naming_it(text, message):
    with pytest.raises(FormatError, match=message):
        decode_manifest(text, "out/manifest.json")


def _dead(source: str, record, kind: str = "bad_crc") -> dict:
    return {"source": source, "record": record, "kind": kind, "stage": "read", "message": f"{source} {record}"}


def test_a_compact_summary_counts_its_dead_letters_instead_of_carrying_them():
    def summary(n: int) -> dict:
        dead = [_dead("/in/a", r, "duplicate" if r % 3 else "bad_crc") for r in range(n)]
        return {
            "shard": 0,
            "name": "training-000000",
            "scenes": 0,
            "keys": [],
            "files": [],
            "stats": {},
            "dead_letter": dead,
        }

    small, large = compact_summary(summary(3)), compact_summary(summary(3000))
    assert "dead_letter" not in large and large["dead_letters"] == 3000
    assert large["dead_letter_kinds"] == {"bad_crc": 1000, "duplicate": 2000}
    assert len(json.dumps(large)) - len(json.dumps(small)) < 10
    assert compact_summary(large) == large


def test_dead_letters_merged_from_shards_and_files_are_in_sort_key_order():
    shards = [[_dead("/in/a", 0), _dead("/in/a", 3)], [], [_dead("/in/a", 7), _dead("/in/c", 1)], [_dead("/in/e", 0)]]
    files = [_dead("/in/d", None, "unreadable"), _dead("/in/b", None, "unreadable"), _dead("/in/c", None, "unreadable")]
    merged = list(sorted_dead_letters(iter(shards), files))
    everything = [e for dead in shards for e in dead] + files
    assert merged == sorted(everything, key=dead_letter_sort_key)
    assert [(e["source"], e["record"]) for e in merged][2:6] == [
        ("/in/a", 7),
        ("/in/b", None),
        ("/in/c", None),
        ("/in/c", 1),
    ]
