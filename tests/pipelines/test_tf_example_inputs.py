"""The preprocessing pipeline on WOMD tf.Example inputs: the same guarantees as on Scenarios."""

from __future__ import annotations

import json
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import make_scene, replace
from tests.pipelines.conftest import NUM_FILES, SCENES_PER_FILE, run_preprocess, tree_digest

pytestmark = pytest.mark.etl


@pytest.fixture(scope="module")
def tfex_inputs(tmp_path_factory) -> Path:
    """The synth_inputs scenes (seed 0) as tf.Example records."""
    from kraken.synth.writer import write_files

    out = tmp_path_factory.mktemp("synth_tfex")
    write_files(
        str(out), num_files=NUM_FILES, scenes_per_file=SCENES_PER_FILE, seed=0, workers=1, record_format="tf_example"
    )
    return out


@pytest.fixture(scope="module")
def tfex_reference(tfex_inputs, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tfex_reference") / "out"
    assert run_preprocess(tfex_inputs / "*", out) == 0
    return out


def _metas(out: Path) -> list[dict]:
    metas = []
    for tar_path in sorted((out / "shards").glob("*.tar")):
        with tarfile.open(tar_path) as tar:
            for member in tar.getmembers():
                if member.name.endswith(".meta.json"):
                    metas.append(json.loads(tar.extractfile(member).read()))
    return metas


def test_tf_example_inputs_are_deterministic_for_any_worker_count(tfex_reference, tfex_inputs, tmp_path):
    single = tmp_path / "single"
    explicit = tmp_path / "explicit"
    assert run_preprocess(tfex_inputs / "*", single, workers=1) == 0
    assert run_preprocess(tfex_inputs / "*", explicit, "--input-format", "tf_example") == 0
    expected = tree_digest(tfex_reference)
    assert any(p.endswith(".tar") for p in expected)
    assert tree_digest(single) == expected
    assert tree_digest(explicit) == expected


def test_the_absent_speed_limit_is_marked_in_meta_stats_and_manifest(tfex_reference, synth_inputs, tmp_path, capsys):
    scenes = NUM_FILES * SCENES_PER_FILE
    metas = _metas(tfex_reference)
    assert len(metas) == scenes
    assert all(m["input_format"] == "tf_example" and m["absent_channels"] == ["lane_speed_limit"] for m in metas)
    stats = json.loads((tfex_reference / "stats.json").read_text())
    assert stats["input_formats"] == {"tf_example": scenes}
    assert stats["absent_channel_scenes"] == {"lane_speed_limit": scenes}
    assert stats["raster_channels"]["lane_speed_limit"]["absent_scenes"] == scenes
    assert stats["raster_channels"]["lane_speed_limit"]["sum"] == 0  # not counted as zeros
    assert stats["raster_channels"]["lane"]["sum"] > 0
    totals = json.loads((tfex_reference / "manifest.json").read_text())["totals"]
    assert totals["absent_channel_scenes"] == {"lane_speed_limit": scenes}
    from kraken.cli import main

    main(["inspect", "stats", str(tfex_reference)])
    (row,) = [line for line in capsys.readouterr().out.splitlines() if line.strip().startswith("lane_speed_limit")]
    assert row.endswith(f"absent in {scenes} scenes")
    # The same scenes from Scenario files: every channel present, the same scenario ids.
    out = tmp_path / "scenario"
    assert run_preprocess(synth_inputs / "*", out) == 0
    scenario_metas = _metas(out)
    assert all(m["input_format"] == "scenario" and m["absent_channels"] == [] for m in scenario_metas)
    assert sorted(m["scenario_id"] for m in scenario_metas) == sorted(m["scenario_id"] for m in metas)
    assert json.loads((out / "stats.json").read_text())["absent_channel_scenes"] == {}


def _bad_tf_example_inputs(folder: Path) -> None:
    """bad_tfex.tfrecord: good, missing key, wrong shape, NaN, a Scenario (mixed), good;
    scenario_first.tfrecord: a Scenario, then a tf.Example (mixed the other way)."""
    from kraken.synth.tf_example import example_bytes_from_features, tf_example_features_from_scene
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import write_records

    folder.mkdir(parents=True, exist_ok=True)
    base = make_scene()

    def example(sid, change=None):
        features = tf_example_features_from_scene(replace(base, scenario_id=sid))
        if change:
            change(features)
        return example_bytes_from_features(features)

    def nan(f):
        x = f["state/future/velocity_x"].copy()
        x[np.flatnonzero(f["state/future/valid"] == 1)[5]] = np.nan
        f["state/future/velocity_x"] = x

    records = [
        example("tfexgood00000001"),
        example("tfexnokey0000000", lambda f: f.pop("state/past/y")),
        example("tfexshape0000000", lambda f: f.__setitem__("roadgraph_samples/id", f["roadgraph_samples/id"][:-3])),
        example("tfexnan000000000", nan),
        scenario_bytes_from_scene(replace(base, scenario_id="scenarioinmixed0")),
        example("tfexgood00000002"),
    ]
    write_records(str(folder / "bad_tfex.tfrecord"), records)
    write_records(
        str(folder / "scenario_first.tfrecord"),
        [
            scenario_bytes_from_scene(replace(base, scenario_id="scenariofirst000")),
            example("tfexafterscenari"),
        ],
    )


def test_bad_tf_example_records_go_to_the_dead_letters_naming_file_record_field(tmp_path):
    _bad_tf_example_inputs(tmp_path / "in")
    out = tmp_path / "out"
    assert run_preprocess(tmp_path / "in" / "*", out) == 0
    dead = {
        (Path(e["source"]).name, e["record"]): e
        for e in map(json.loads, (out / "dead_letter.jsonl").read_text().splitlines())
    }
    assert {k: (e["kind"], e["field"]) for k, e in dead.items()} == {
        ("bad_tfex.tfrecord", 1): ("missing_field", "state/past/y"),
        ("bad_tfex.tfrecord", 2): ("wrong_shape", "roadgraph_samples/id"),
        ("bad_tfex.tfrecord", 3): ("non_finite", dead[("bad_tfex.tfrecord", 3)]["field"]),
        ("bad_tfex.tfrecord", 4): ("mixed_formats", None),
        ("scenario_first.tfrecord", 1): ("mixed_formats", None),
    }
    assert dead[("bad_tfex.tfrecord", 3)]["field"].startswith("state/future/velocity_x[")
    assert dead[("bad_tfex.tfrecord", 1)]["scenario_id"] == "tfexnokey0000000"
    assert dead[("bad_tfex.tfrecord", 4)]["scenario_id"] == "scenarioinmixed0"
    assert "record 4" in dead[("bad_tfex.tfrecord", 4)]["message"]
    assert "first record is a tf.Example" in dead[("bad_tfex.tfrecord", 4)]["message"]
    assert "first record is a Scenario" in dead[("scenario_first.tfrecord", 1)]["message"]
    ids = sorted(m["scenario_id"] for m in _metas(out))
    assert ids == ["scenariofirst000", "tfexgood00000001", "tfexgood00000002"]


def test_a_tf_example_run_resumes_to_identical_bytes(tfex_reference, tfex_inputs, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(tfex_reference, out)
    shards = out / "shards"
    # An interrupted run: no manifest, the last shard not written.
    for name in ("manifest.json", "stats.json", "dead_letter.jsonl"):
        (out / name).unlink()
    last = sorted(p.name.split(".")[0] for p in shards.glob("*.summary.json"))[-1]
    for path in shards.glob(f"{last}.*"):
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    kept = {p.name: p.read_bytes() for p in shards.glob("*.summary.json")}
    assert run_preprocess(tfex_inputs / "*", out) == 0
    assert tree_digest(out) == tree_digest(tfex_reference)
    assert {p: (shards / p).read_bytes() for p in kept} == kept
