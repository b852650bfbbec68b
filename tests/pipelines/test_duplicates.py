"""Copies of one scenario id: the first copy that decodes and featurizes is kept, whatever fails
before it (bad CRC, truncation, not a Scenario, a featurizer error, another split's shape), in
any shard, with 1 or 2 workers, on a rerun and on the Dask runner; duplicates say whether they
are byte-identical to the kept copy."""

from __future__ import annotations

import json
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import make_scene, replace
from tests.pipelines.conftest import run_preprocess, tree_digest

pytestmark = pytest.mark.etl


def _bytes(scene) -> bytes:
    from kraken.womd.encode import scenario_bytes_from_scene

    return scenario_bytes_from_scene(scene)


def _without_sdc(scene) -> bytes:
    from kraken.womd.wire import encode_varint

    data = _bytes(scene)
    field = b"\x30" + encode_varint(scene.sdc_track_index)
    assert data.count(field) == 1
    return data.replace(field, b"")


def _with_nan(scene) -> bytes:
    x = scene.tracks.x.copy()
    x[1, 50] = np.nan
    return _bytes(replace(scene, tracks=replace(scene.tracks, x=x)))


def _break_crc(path: Path, record: int) -> None:
    """Flips a payload byte of one record of `path` (its data CRC then fails)."""
    data = bytearray(path.read_bytes())
    offset = 0
    for _ in range(record):
        offset += 16 + int.from_bytes(data[offset : offset + 8], "little")
    data[offset + 12 + 200] ^= 0xFF
    path.write_bytes(bytes(data))


def _tar_keys(out: Path) -> dict[str, str]:
    """scenario id -> the source of its sample, over every tar of an output."""
    from kraken.format import decode_members

    found: dict[str, str] = {}
    for tar_path in sorted((out / "shards").glob("*.tar")):
        with tarfile.open(tar_path) as tar:
            members: dict[str, dict] = {}
            for m in tar.getmembers():
                key, suffix = m.name.split(".", 1)
                members.setdefault(key, {})[suffix] = tar.extractfile(m).read()
        for key, group in members.items():
            assert key not in found, f"{key} is in the output twice"
            found[key] = decode_members(group).meta["source"]
    return found


def _dead(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "dead_letter.jsonl").read_text().splitlines()]


def write_copies(folder: Path) -> dict:
    """Inputs where, for each way a record can fail, a failing copy of an id comes before its
    good copy (in another file and shard, or in the same shard), and later copies that are
    byte-identical, differ in content, or fail their CRC. Returns what the run should give."""
    from kraken.womd.tfrecord import record_frame, write_records

    folder.mkdir(parents=True)
    base = make_scene()
    scene = {
        name: replace(base, scenario_id=f"{name:0<16}")
        for name in ("crc", "notscen", "nosdc", "split", "nan", "cut", "same", "nosdc2", "same2", "other")
    }
    sid = {name: s.scenario_id for name, s in scene.items()}
    good = {name: _bytes(s) for name, s in scene.items()}
    # a-broken.tfrecord: shards 0-1 (3 records a shard); every record fails.
    write_records(
        str(folder / "a-broken.tfrecord"),
        [
            good["crc"],  # its data CRC is broken below
            good["notscen"] + b"\x07",  # the id reads, the rest is not a message (CRC valid)
            _without_sdc(scene["nosdc"]),
            _bytes(replace(make_scene(11), scenario_id=sid["split"])),  # a testing record in a training run
            _with_nan(scene["nan"]),
        ],
    )
    _break_crc(folder / "a-broken.tfrecord", 0)
    # b-good.tfrecord: a failing copy and its good copy in the same shard, then the good copies.
    write_records(
        str(folder / "b-good.tfrecord"),
        [
            _without_sdc(scene["nosdc2"]),
            good["nosdc2"],
            *(good[n] for n in ("crc", "notscen", "nosdc", "split", "nan", "cut", "same", "same2", "other")),
        ],
    )
    # c-copies.tfrecord: later copies: byte-identical, another version, one whose CRC fails,
    # then a file cut in the middle of a copy.
    moved = replace(scene["other"], tracks=replace(scene["other"].tracks, x=scene["other"].tracks.x + 1.0))
    write_records(str(folder / "c-copies.tfrecord"), [good["same"], _bytes(moved), good["same2"]])
    _break_crc(folder / "c-copies.tfrecord", 2)
    (folder / "d-cut.tfrecord").write_bytes(record_frame(good["cut"])[:-500])
    a, b, c, d = (
        str(folder / n) for n in ("a-broken.tfrecord", "b-good.tfrecord", "c-copies.tfrecord", "d-cut.tfrecord")
    )
    return {
        "kept": {s: b for s in sid.values()},
        # (source, record) -> (kind, the id it names, the kept copy's (source, record) or None)
        "dead": {
            (a, 0): ("bad_crc", None, None),
            (a, 1): ("not_a_scenario", sid["notscen"], (b, 3)),
            (a, 2): ("missing_field", sid["nosdc"], (b, 4)),
            (a, 3): ("split_mismatch", sid["split"], (b, 5)),
            (a, 4): ("non_finite", sid["nan"], (b, 6)),
            (b, 0): ("missing_field", sid["nosdc2"], (b, 1)),
            (c, 0): ("duplicate", sid["same"], (b, 8)),
            (c, 1): ("duplicate", sid["other"], (b, 10)),
            (c, 2): ("bad_crc", None, None),
            (d, 0): ("truncated", None, None),
        },
        "identical": {(c, 0): True, (c, 1): False},
    }


def check_copies(out: Path, expected: dict) -> None:
    assert _tar_keys(out) == expected["kept"]
    dead = {(e["source"], e["record"]): e for e in _dead(out)}
    kept_copy = lambda e: (e["kept_copy"]["source"], e["kept_copy"]["record"]) if "kept_copy" in e else None  # noqa: E731
    assert {k: (e["kind"], e["scenario_id"], kept_copy(e)) for k, e in dead.items()} == expected["dead"]
    for where, identical in expected["identical"].items():
        e = dead[where]
        assert e["identical"] is identical
        assert e["kept_copy"]["source"] in e["message"] and e["source"] in e["message"]
        assert ("byte-identical" in e["message"]) is identical
    manifest = json.loads((out / "manifest.json").read_text())
    totals = manifest["totals"]
    assert totals["records_in"] == totals["scenes_out"] + len(dead) == 10 + 10
    assert totals["duplicates"] == 2
    assert totals["duplicates_by_content"] == {"identical": 1, "differing": 1}


def test_the_first_copy_that_featurizes_is_kept_whatever_fails_before_it(tmp_path):
    from kraken.inspect.check import validate_output
    from kraken.inspect.output import Output

    expected = write_copies(tmp_path / "in")
    two = tmp_path / "two"
    assert run_preprocess(tmp_path / "in" / "*", two, workers=2) == 0
    check_copies(two, expected)
    assert validate_output(Output(str(two)))["problems"] == []

    one = tmp_path / "one"
    assert run_preprocess(tmp_path / "in" / "*", one, workers=1) == 0
    assert tree_digest(one) == tree_digest(two)
    # A rerun that rewrites the shards holding a failing copy and a kept one (0 and 3), with the
    # shards that decided them already complete.
    for name in ("training-00000", "training-00003"):
        for path in (one / "shards").glob(f"{name}.*"):
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    (one / "manifest.json").unlink()
    assert run_preprocess(tmp_path / "in" / "*", one, workers=2) == 0
    assert tree_digest(one) == tree_digest(two)


@pytest.mark.parametrize("shard_size", [1, 64])
def test_shard_boundaries_do_not_change_which_copy_is_kept(tmp_path, shard_size):
    expected = write_copies(tmp_path / "in")
    out = tmp_path / "out"
    assert run_preprocess(tmp_path / "in" / "*", out, "--scenes-per-shard", str(shard_size), workers=2) == 0
    check_copies(out, expected)


def test_a_damaged_copy_of_the_real_record_sorted_first_does_not_shadow_the_intact_one(womd_fixture_path, tmp_path):
    (tmp_path / "in").mkdir()
    shutil.copyfile(womd_fixture_path, tmp_path / "in" / "real-a.tfrecord")
    data = bytearray(womd_fixture_path.read_bytes())
    data[5000:5016] = b"\xff" * 16
    (tmp_path / "in" / "bad.tfrecord").write_bytes(bytes(data))
    out = tmp_path / "out"
    assert run_preprocess(tmp_path / "in" / "*", out, workers=1) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["scenes_out"] == 1 and manifest["totals"]["errors_by_kind"] == {"bad_crc": 1}
    assert list(_tar_keys(out).values()) == [str(tmp_path / "in" / "real-a.tfrecord")]
    (dead,) = _dead(out)
    assert dead["source"] == str(tmp_path / "in" / "bad.tfrecord") and dead["scenario_id"] is None


def test_the_dask_runner_keeps_the_same_copies(tmp_path):
    distributed = pytest.importorskip("distributed", minversion="2024.4.2", reason="Beam's DaskRunner needs it")

    expected = write_copies(tmp_path / "in")
    local, dask = tmp_path / "local", tmp_path / "dask"
    assert run_preprocess(tmp_path / "in" / "*", local, workers=1) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        assert (
            run_preprocess(
                tmp_path / "in" / "*",
                dask,
                "--runner=DaskRunner",
                f"--dask_client_address={cluster.scheduler_address}",
                workers=1,
            )
            == 0
        )
    check_copies(dask, expected)
    assert tree_digest(dask) == tree_digest(local)


def test_a_scenario_with_two_scenario_ids_is_refused_and_copies_that_all_fail_name_no_kept_copy(tmp_path):
    """Protobuf reads the last of a repeated singular field, the planner's scan the first: a
    record holding two ids would be compared with the copies of one and written under the other."""
    from kraken.womd.tfrecord import write_records

    (tmp_path / "in").mkdir()
    p, q, r = (replace(make_scene(), scenario_id=f"{name:0<16}") for name in ("p", "q", "r"))
    twice = _bytes(p) + b"\x2a\x10" + q.scenario_id.encode()  # decodes as q, claims p
    write_records(str(tmp_path / "in" / "a.tfrecord"), [twice, _without_sdc(r)])
    write_records(str(tmp_path / "in" / "b.tfrecord"), [_bytes(q), _without_sdc(r)])
    out = tmp_path / "out"
    assert run_preprocess(tmp_path / "in" / "*", out, "--scenes-per-shard", "1", workers=2) == 0
    a, b = str(tmp_path / "in" / "a.tfrecord"), str(tmp_path / "in" / "b.tfrecord")
    assert _tar_keys(out) == {q.scenario_id: b}
    dead = {(e["source"], e["record"]): e for e in _dead(out)}
    assert {k: (e["kind"], e["field"], "kept_copy" in e) for k, e in dead.items()} == {
        (a, 0): ("not_a_scenario", "scenario_id", False),
        (a, 1): ("missing_field", "sdc_track_index", False),
        (b, 1): ("missing_field", "sdc_track_index", False),
    }
    assert "'p000000000000000'" in dead[(a, 0)]["message"] and "'q000000000000000'" in dead[(a, 0)]["message"]
