"""An output is a dataset: every record accounted for, scenario ids unique across all shards
(whichever shard or file the copies are in), samples consistent with the run's split."""

from __future__ import annotations

import json
import shutil
import tarfile
from pathlib import Path

import pytest

from tests.helpers import make_scene, replace
from tests.pipelines.conftest import run_preprocess, tree_digest

pytestmark = pytest.mark.etl


def _write_mixed_inputs(folder: Path, synth_inputs: Path) -> list[Path]:
    """A copy of a whole synthetic file (its ids again, in other shards), and a file with a
    testing-shaped record, a training record, and that record again two records later."""
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import write_records

    folder.mkdir()
    first = sorted(synth_inputs.iterdir())[0]
    shutil.copyfile(first, folder / "copy-of-first.tfrecord")
    scene = make_scene()
    again = scenario_bytes_from_scene(replace(scene, scenario_id="twice00000000000"))
    write_records(
        str(folder / "mixed.tfrecord"),
        [
            scenario_bytes_from_scene(replace(make_scene(11), scenario_id="testshape0000000")),
            again,
            scenario_bytes_from_scene(replace(scene, scenario_id="once000000000000")),
            again,
        ],
    )
    return [synth_inputs / "*", folder / "*"]


def _tar_ids(path: Path) -> list[str]:
    with tarfile.open(path) as tar:
        return list(dict.fromkeys(m.name.split(".", 1)[0] for m in tar.getmembers()))


def test_duplicates_and_records_of_another_split_are_dead_letters_with_one_kept_copy(synth_inputs, tmp_path):
    from kraken.inspect.check import validate_output
    from kraken.inspect.output import Output
    from kraken.womd.records import peek_scenario_id
    from kraken.womd.tfrecord import read_records

    inputs = _write_mixed_inputs(tmp_path / "mixed", synth_inputs)
    two = tmp_path / "two"
    assert run_preprocess(inputs, two, workers=2) == 0
    manifest = json.loads((two / "manifest.json").read_text())
    dead = [json.loads(line) for line in (two / "dead_letter.jsonl").read_text().splitlines()]

    # Every record of every input: in exactly one shard, or in the dead letters.
    records = {}
    for entry in manifest["inputs"]:
        for rec in read_records(entry["path"]):
            records[(entry["path"], rec.index)] = peek_scenario_id(rec.data)
    kept = {}
    for shard in (s for s in manifest["shards"] if s["scenes"]):  # a shard of dead letters has no tar
        for sid in _tar_ids(two / "shards" / f"{shard['name']}.tar"):
            assert sid not in kept, f"{sid} is in the output twice"
            kept[sid] = shard["name"]
    assert len(kept) + len(dead) == len(records) == manifest["totals"]["records_in"]

    # The kept copy of an id is its first occurrence in the sorted input; the others name it.
    first = {}
    for where in sorted(records):
        first.setdefault(records[where], where)
    duplicates = [e for e in dead if e["kind"] == "duplicate"]
    assert len(duplicates) == len(records) - len(first) == 5 + 1
    for e in duplicates:
        assert first[e["scenario_id"]] == (e["kept_copy"]["source"], e["kept_copy"]["record"])
        assert (e["source"], e["record"]) != first[e["scenario_id"]] and e["scenario_id"] in kept
        assert e["kept_copy"]["source"] in e["message"] and e["source"] in e["message"]
    (mismatch,) = [e for e in dead if e["kind"] == "split_mismatch"]
    assert mismatch["scenario_id"] == "testshape0000000" and mismatch["source"].endswith("mixed.tfrecord")
    assert manifest["totals"]["duplicates"] == 6
    assert manifest["totals"]["errors_by_kind"] == {"duplicate": 6, "split_mismatch": 1}
    assert validate_output(Output(str(two)))["problems"] == []
    # validate streams the dead letters against the summaries': a line dropped, lines reordered.
    broken = tmp_path / "broken"
    shutil.copytree(two, broken)
    lines = (two / "dead_letter.jsonl").read_text().splitlines(keepends=True)
    (broken / "dead_letter.jsonl").write_text("".join(lines[:2] + lines[3:]))
    problems = validate_output(Output(str(broken)))["problems"]
    assert "dead_letter.jsonl: lacks 1 entries of the shard summaries" in problems
    assert f"dead_letter.jsonl: {len(lines) - 1} entries; the manifest counts {len(lines)} errors" in problems
    (broken / "dead_letter.jsonl").write_text("".join(lines[::-1]))
    problems = validate_output(Output(str(broken)))["problems"]
    assert any("is out of order" in p for p in problems) and any("lacks" in p for p in problems)

    # The same bytes with one worker, and after a resume that rewrites a shard with duplicates.
    one = tmp_path / "one"
    assert run_preprocess(inputs, one, workers=1) == 0
    assert tree_digest(one) == tree_digest(two)
    shard = next(
        s
        for s in manifest["shards"]
        if any(
            e["kind"] == "duplicate"
            for e in json.loads((one / "shards" / f"{s['name']}.summary.json").read_text())["dead_letter"]
        )
    )
    for path in (one / "shards").glob(f"{shard['name']}.*"):
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    (one / "manifest.json").unlink()
    assert run_preprocess(inputs, one, workers=2) == 0
    assert tree_digest(one) == tree_digest(two)


def test_a_testing_run_keeps_testing_records_and_dead_letters_the_rest(tmp_path):
    from kraken.womd.encode import scenario_bytes_from_scene
    from kraken.womd.tfrecord import write_records

    (tmp_path / "in").mkdir()
    write_records(
        str(tmp_path / "in" / "a.tfrecord"),
        [scenario_bytes_from_scene(replace(make_scene(11), scenario_id=f"test{i:012d}")) for i in range(4)]
        + [scenario_bytes_from_scene(replace(make_scene(), scenario_id="train00000000000"))],
    )
    out = tmp_path / "out"
    assert run_preprocess(tmp_path / "in" / "*", out, "--split", "testing", workers=1) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["totals"]["scenes_out"] == 4 and manifest["totals"]["errors_by_kind"] == {"split_mismatch": 1}
    from kraken.format.zarr_store import ZarrShard

    stores = [ZarrShard(str(p)) for p in sorted((out / "shards").glob("*.zarr"))]
    assert [sid for s in stores for sid in s.scenario_ids] == [f"test{i:012d}" for i in range(4)]


def test_duplicates_among_tf_example_inputs_are_found_at_plan_time(tmp_path):
    from kraken.synth.writer import write_files

    write_files(str(tmp_path / "in"), num_files=1, scenes_per_file=4, seed=0, workers=1, record_format="tf_example")
    (original,) = sorted((tmp_path / "in").iterdir())
    shutil.copyfile(original, tmp_path / "in" / "z-copy.tfrecord")
    out = tmp_path / "out"
    assert run_preprocess(tmp_path / "in" / "*", out, workers=1) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    dead = [json.loads(line) for line in (out / "dead_letter.jsonl").read_text().splitlines()]
    assert manifest["totals"]["duplicates"] == 4 and manifest["totals"]["scenes_out"] == 4
    assert {(e["kind"], e["stage"], e["source"]) for e in dead} == {
        ("duplicate", "plan", str(tmp_path / "in" / "z-copy.tfrecord"))
    }
    assert all(e["kept_copy"]["source"] == str(original) for e in dead)
