"""Bad shards: missing, truncated, unknown contract version, pickle members; stop or skip and count."""

from __future__ import annotations

import json
import shutil

import pytest

from tests.kraken.data.conftest import write_tar

pytestmark = pytest.mark.train


def _items(ds):
    return list(ds)


def _broken_dir(tmp_path, tar_paths, samples):
    """Copies of the good shards plus one bad shard of each kind; returns (good, bad) paths."""
    from kraken.format import encode_members

    good = []
    for p in tar_paths[:3]:
        dest = tmp_path / p.rsplit("/", 1)[-1]
        shutil.copy(p, dest)
        good.append(str(dest))
    data = open(tar_paths[3], "rb").read()
    (tmp_path / "truncated.tar").write_bytes(data[: len(data) // 2 + 100])
    write_tar(tmp_path / "pickle.tar", samples[:1], extra={"x.pyd": b"\x80\x04K\x01."})
    members = encode_members(samples[1])
    meta = json.loads(members["meta.json"])
    meta["contract_version"] = 2  # the previous contract: its shards are refused
    members["meta.json"] = json.dumps(meta).encode()
    write_tar(tmp_path / "version.tar", None, members={samples[1].scenario_id: members})
    bad = {
        "missing": str(tmp_path / "missing.tar"),
        "truncated": str(tmp_path / "truncated.tar"),
        "pickle": str(tmp_path / "pickle.tar"),
        "version": str(tmp_path / "version.tar"),
    }
    return good, bad


@pytest.mark.parametrize(
    "kind,message",
    [
        ("missing", "no such shard"),
        ("truncated", "cannot read the tar"),
        ("pickle", "member x.pyd is a pickle"),
        ("version", "contract version 2 is not supported"),
    ],
)
def test_bad_shard_stops_with_its_name(tmp_path, tar_paths, samples, kind, message):
    from kraken.data import ShardError, ShardStream

    good, bad = _broken_dir(tmp_path, tar_paths, samples)
    ds = ShardStream([good[0], bad[kind]], shuffle_shards=False, shuffle_buffer=0)
    with pytest.raises(ShardError, match=message) as info:
        _items(ds)
    assert info.value.url == bad[kind] and info.value.kind == kind
    assert bad[kind] in str(info.value)


def test_pickle_member_is_never_decoded(tmp_path, tar_paths, samples, monkeypatch):
    import pickle

    from kraken.data import ShardError, read_tar_shard

    _, bad = _broken_dir(tmp_path, tar_paths, samples)
    monkeypatch.setattr(pickle, "loads", lambda *a, **k: pytest.fail("unpickled a shard member"))
    with pytest.raises(ShardError, match="refusing the whole shard"):
        read_tar_shard(bad["pickle"])


def test_skip_counts_bad_shards_and_the_count_reaches_the_loop(tmp_path, tar_paths, samples):
    from torch.utils.data import DataLoader

    from kraken.data import PositionTracker, ShardStream, collate

    good, bad = _broken_dir(tmp_path, tar_paths, samples)
    ds = ShardStream([*good, *bad.values()], handler="skip", seed=0, shuffle_buffer=2)
    loader = DataLoader(ds, batch_size=1, num_workers=2, collate_fn=collate)
    tracker = PositionTracker(loader)
    ids = []
    for batch in loader:
        tracker.update(batch)
        ids += batch.scenario_id
    expected = sorted(s.scenario_id for s in samples[:6])
    assert sorted(ids) == expected
    errors = tracker.errors
    # Every worker reports with its items; a worker whose bad shards come after its last item
    # reports them to nobody, so the loop sees at most the 4 and at least those reported.
    assert errors["samples"] == 0 and 1 <= errors["shards"] <= 4
    assert all(any(url in m for url in bad.values()) for m in errors["messages"])


def test_skip_in_process_counts_every_bad_shard(tmp_path, tar_paths, samples):
    from kraken.data import ShardStream

    good, bad = _broken_dir(tmp_path, tar_paths, samples)
    # Bad shards first: every later item carries the full count.
    ds = ShardStream([*bad.values(), *good], handler="skip", shuffle_shards=False, shuffle_buffer=0)
    items = _items(ds)
    assert len(items) == 6
    shards, skipped_samples, messages = items[-1].errors
    assert (shards, skipped_samples) == (4, 0)
    for kind, url in bad.items():
        assert any(url in m and f"[{kind}]" in m for m in messages)


def test_corrupt_sample_is_counted_as_a_sample(tmp_path, samples):
    from kraken.data import ShardError, ShardStream
    from kraken.format import encode_members

    members = {s.scenario_id: encode_members(s) for s in samples[:3]}
    bad_key = samples[1].scenario_id
    raster = bytearray(members[bad_key]["raster.ktb"])
    raster[-20:] = b"\0" * 20  # breaks the zstd frame, not the tar
    members[bad_key]["raster.ktb"] = bytes(raster)
    path = write_tar(tmp_path / "s.tar", None, members=members)
    with pytest.raises(ShardError, match=f"{bad_key}.raster.ktb") as info:
        _items(ShardStream([str(path)], shuffle_buffer=0))
    assert info.value.kind == "sample" and str(path) in str(info.value)
    items = _items(ShardStream([str(path)], shuffle_buffer=0, handler="skip"))
    assert sorted(it.sample.scenario_id for it in items) == sorted(set(members) - {bad_key})
    # The count reaches the loop with the items after the skip: no bad shard, one bad sample,
    # and its message names the shard, the sample's member and the kind.
    shards, skipped_samples, (message,) = items[-1].errors
    assert (shards, skipped_samples) == (0, 1)
    assert message.startswith(f"{path}: {bad_key}.raster.ktb: ") and message.endswith("[sample]")


def test_unknown_members_are_ignored_and_incomplete_samples_refused(tmp_path, samples):
    from kraken.data import ShardError, read_tar_shard
    from kraken.format import encode_members

    path = write_tar(tmp_path / "extra.tar", samples[:2], extra={f"{samples[0].scenario_id}.notes.txt": b"hi"})
    raw = read_tar_shard(str(path))
    assert [sorted(r) for r in raw] == [["__key__", "__url__", "agents.ktb", "map.ktb", "meta.json", "raster.ktb"]] * 2
    members = encode_members(samples[0])
    del members["agents.ktb"]
    path = write_tar(tmp_path / "partial.tar", None, members={samples[0].scenario_id: members})
    with pytest.raises(ShardError, match="lacks member.s. agents.ktb"):
        read_tar_shard(str(path))
    # A tar cut at a member boundary is a valid, shorter tar: the manifest count catches it.
    with pytest.raises(ShardError, match="holds 2 samples, the manifest says 3") as info:
        read_tar_shard(str(tmp_path / "extra.tar"), expected=3)
    assert info.value.kind == "truncated"


def test_handler_argument_is_checked(tar_paths):
    from kraken.data import ShardStream

    with pytest.raises(ValueError, match="handler should be 'raise', 'skip' or a callable"):
        ShardStream(tar_paths, handler="ignore")


def test_handler_returning_false_stops_quietly(tmp_path, tar_paths, samples):
    # webdataset's convention: False means stop here without raising (e.g. wds.ignore_and_stop).
    import webdataset as wds

    from kraken.data import ShardStream

    good, bad = _broken_dir(tmp_path, tar_paths, samples)
    items = _items(
        ShardStream(
            [good[0], bad["truncated"], good[1]], handler=wds.ignore_and_stop, shuffle_shards=False, shuffle_buffer=0
        )
    )
    assert [it.sample.scenario_id for it in items] == sorted(s.scenario_id for s in samples[:2])
