"""BuildShardFn: one task -> the shard's files with its good scenes and its dead letters; a shard
whose summary exists is neither read nor written again."""

from __future__ import annotations

import json
import tarfile

import pytest

from kraken.format.manifest import compact_summary
from pipelines.build import BuildShardFn
from pipelines.read import match_inputs, scan_framing, shard_tasks
from pipelines.shard import plan_layout
from tests.helpers import make_scene, replace

pytestmark = pytest.mark.etl


@pytest.fixture
def task(tmp_path):
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import record_frame

    scene = make_scene(12)  # one step after the current one: a training-shaped record, small
    good = [scenario_bytes_from_scene(replace(scene, scenario_id=f"s{i:015d}")) for i in (2, 1)]
    frames = [record_frame(good[0]), record_frame(b"\x08\x01 not a scenario"), record_frame(good[1])]
    (tmp_path / "in.tfrecord").write_bytes(b"".join(frames))
    framings = [scan_framing(f)[0] for f in match_inputs([str(tmp_path / "in.tfrecord")])]
    (only,) = shard_tasks(plan_layout(framings, 8), {f.file.index: f.offsets for f in framings})
    return only


def _fn(out, formats=("wds", "zarr")):
    from kraken.features import FeaturizeConfig

    fn = BuildShardFn(str(out), "training", formats, {"split": "training"}, FeaturizeConfig())
    fn.setup()
    return fn


def test_a_shard_holds_its_good_scenes_in_input_order_and_its_dead_letters(task, tmp_path):
    from kraken.format.zarr_store import ZarrShard

    (summary,) = _fn(tmp_path / "out").process(task)
    # The summary that travels to the manifest leaves the ids and dead letters out (it counts
    # them); the committed file has them.
    on_disk = json.loads((tmp_path / "out" / "shards" / "training-000000.summary.json").read_text())
    assert summary == compact_summary(on_disk) and "keys" not in summary and "dead_letter" not in summary
    keys = on_disk["keys"]
    assert keys == ["s000000000000002", "s000000000000001"] and summary["scenes"] == 2
    assert [(e["record"], e["kind"], e["stage"]) for e in on_disk["dead_letter"]] == [(1, "not_a_scenario", "decode")]
    assert summary["dead_letters"] == 1 and summary["dead_letter_kinds"] == {"not_a_scenario": 1}
    shards = tmp_path / "out" / "shards"
    with tarfile.open(shards / "training-000000.tar") as tar:
        assert list(dict.fromkeys(m.name.split(".")[0] for m in tar.getmembers())) == keys
    store = ZarrShard(str(shards / "training-000000.zarr"))
    assert len(store) == 2 and [store[i].scenario_id for i in range(2)] == keys


def test_a_complete_shard_is_neither_read_nor_rewritten(task, tmp_path):
    out = tmp_path / "out"
    (summary,) = _fn(out, ("wds",)).process(task)
    tar = out / "shards" / "training-000000.tar"
    tar.write_bytes(b"changed")
    (tmp_path / "in.tfrecord").write_bytes(b"")  # would fail if it were read again
    assert list(_fn(out, ("wds",)).process(task)) == [summary]
    assert tar.read_bytes() == b"changed"


def test_a_record_that_breaks_the_featurizer_unexpectedly_is_a_dead_letter_not_a_failed_run(tmp_path):
    """An agent type outside WOMD's enum passes the decoder here and used to crash the shard's
    statistics; whatever the cause, one record ends in the dead letters and its shard is written."""
    import numpy as np

    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import write_records

    scene = make_scene(12)
    odd_types = scene.tracks.object_type.copy()
    odd_types[1] = 81
    odd = replace(
        scene, scenario_id="oddtype000000000", tracks=replace(scene.tracks, object_type=odd_types.astype(np.int8))
    )
    write_records(
        str(tmp_path / "in.tfrecord"),
        [
            scenario_bytes_from_scene(replace(scene, scenario_id=f"s{i:015d}"))
            if i != 1
            else scenario_bytes_from_scene(odd)
            for i in range(3)
        ],
    )
    framings = [scan_framing(f)[0] for f in match_inputs([str(tmp_path / "in.tfrecord")])]
    (task,) = shard_tasks(plan_layout(framings, 8), {f.file.index: f.offsets for f in framings})
    (summary,) = _fn(tmp_path / "out").process(task)
    assert summary["scenes"] == 2
    on_disk = json.loads((tmp_path / "out" / "shards" / "training-000000.summary.json").read_text())
    assert on_disk["keys"] == ["s000000000000000", "s000000000000002"]
    (dead,) = on_disk["dead_letter"]
    assert (dead["record"], dead["scenario_id"]) == (1, "oddtype000000000")
    assert dead["kind"] in ("unexpected", "out_of_range") and dead["message"]
