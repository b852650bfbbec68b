"""A fixed set of fuzz mutants (kraken.synth.mutate): through featurize_record, each a sample or a
RecordError that names its record; among valid records in a pipeline run, each a sample or a
dead letter, and the valid records' samples those of the run without mutants.

The campaign behind these (many seeds, time and memory bounds) is tools/fuzz_pipeline.py.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import time

import numpy as np
import pytest

from kraken.errors import RecordError
from kraken.synth.mutate import FRAMING_MUTATORS, MUTATORS, mutant_at, mutate
from kraken.womd.tfrecord import read_records, record_frame, write_records
from tests.pipelines.conftest import run_preprocess

pytestmark = pytest.mark.etl

MUTANTS = 300
# Only a hang guard: a record takes milliseconds; this fails a loop that never ends, not a slow machine.
HANG_S = 30.0


def _sources(womd_fixture_path) -> list[bytes]:
    from kraken.synth.scenario import generate_scene
    from kraken.synth.tf_example import tf_example_bytes_from_scene
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.encode import scenario_bytes_from_scene

    real = next(read_records(str(womd_fixture_path))).data
    scenes = [generate_scene(seed, "training", 0, 0) for seed in (0, 1)]
    return [
        real,
        tf_example_bytes_from_scene(scene_from_scenario_bytes(real)),
        *(scenario_bytes_from_scene(s) for s in scenes),
        *(tf_example_bytes_from_scene(s) for s in scenes),
    ]


def test_mutants_give_a_sample_or_a_record_error_that_names_the_record(womd_fixture_path):
    from kraken.features import FeaturizeConfig
    from kraken.womd.records import record_format
    from pipelines.featurize import featurize_record
    from pipelines.read import ScenarioRecord

    sources = _sources(womd_fixture_path)
    formats = [record_format(data) for data in sources]
    outcomes = collections.Counter()
    config = FeaturizeConfig()
    for index in range(MUTANTS):
        name, source, data = mutant_at(sources, 0, index)
        rec = ScenarioRecord("fuzz.tfrecord", 0, index, data)  # in a file of its source's format
        start = time.monotonic()
        try:
            sample = featurize_record(rec, config, "training", formats[source], auto=True).sample
            outcomes["sample"] += 1
            for array, valid in (
                (sample.current, None),
                (sample.history, sample.history_valid),
                (sample.future, sample.future_valid),
            ):
                finite = np.isfinite(array) if valid is None else np.isfinite(array) | ~valid[..., None]
                assert finite.all(), (index, name)
        except RecordError as err:
            outcomes[err.kind] += 1
            assert err.kind in RecordError.KINDS and err.kind != "unexpected", (index, name, str(err))
            assert (err.path, err.record) == ("fuzz.tfrecord", index), (index, name, str(err))
        assert time.monotonic() - start < HANG_S, (index, name)
    # The mutants reach the decoder's checks, not only its wire reader.
    assert outcomes["sample"] > MUTANTS // 5 and len(outcomes) >= 6, outcomes


def _shard_samples(output) -> dict[str, dict[str, bytes]]:
    from kraken.format.tar import read_tar_file, tar_samples

    listed = [s for path in sorted((output / "shards").glob("*.tar")) for s in tar_samples(read_tar_file(str(path)))]
    samples = dict(listed)
    assert len(samples) == len(listed)  # no key twice
    return samples


def _slots(paths) -> tuple[set, set]:
    """(path, record) of every record the TFRecord reader yields, and of every one it reports."""
    yielded, reported = set(), set()
    for path in paths:
        errors = []
        yielded.update(
            (str(path), r.index) for r in read_records(str(path), handler=lambda e: errors.append(e) or True)
        )
        reported.update((str(path), e.record) for e in errors if e.record is not None)
    return yielded, reported


def _write_mutant_files(folder, seed: int = 1) -> dict:
    """Files of mutants between valid anchors (each record its own scenario id), one per format,
    and one file per framing mutator of three anchors; returns the anchors' (path, record) by id."""
    from kraken.synth.scenario import generate_scene
    from kraken.synth.tf_example import tf_example_bytes_from_scene
    from kraken.womd.encode import scenario_bytes_from_scene

    encode = {"scenario": scenario_bytes_from_scene, "tf_example": tf_example_bytes_from_scene}
    pool = [generate_scene(seed, "training", 50, k) for k in range(3)]
    anchors = {}

    def anchor(fmt, path, index):
        sid = f"anchor{len(anchors):010d}"
        anchors[sid] = (str(path), index)
        return encode[fmt](dataclasses.replace(pool[len(anchors) % 3], scenario_id=sid))

    for fmt in encode:
        path = folder / f"m-{fmt}.tfrecord"
        records = []
        for i, name in enumerate(MUTATORS):
            if i % 2 == 0:
                records.append(anchor(fmt, path, len(records)))
            rng = np.random.default_rng([seed, i])
            data = encode[fmt](dataclasses.replace(pool[i % 3], scenario_id=f"mutant{fmt[0]}{i:09d}"))
            records.append(mutate(name, data, rng, encode[fmt](pool[(i + 1) % 3])))
        write_records(str(path), records)
    for k, (name, mutator) in enumerate(FRAMING_MUTATORS.items()):
        path = folder / f"z-{name}.tfrecord"
        body = b"".join(record_frame(anchor("scenario", path, r)) for r in range(3))
        path.write_bytes(mutator(body, np.random.default_rng([seed, 100 + k])))
    return anchors


def test_mutants_among_valid_records_are_dead_letters_or_samples_and_leave_the_valid_samples_alone(
    synth_inputs, reference, tmp_path_factory
):
    # Named to sort after synth_inputs: the valid files keep their indices, their records their
    # global positions, so their samples are the reference run's byte for byte.
    folder = tmp_path_factory.mktemp("zz-mutants")
    anchors = _write_mutant_files(folder)
    out = tmp_path_factory.mktemp("fuzz-run") / "out"
    assert run_preprocess([synth_inputs / "*", folder / "*"], out) == 0

    manifest = json.loads((out / "manifest.json").read_text())
    dead = [json.loads(line) for line in (out / "dead_letter.jsonl").read_text().splitlines()]
    per_record = [e for e in dead if e["record"] is not None]
    assert manifest["totals"]["records_in"] == manifest["totals"]["scenes_out"] + len(per_record)
    for entry in dead:
        assert entry["kind"] in RecordError.KINDS and entry["kind"] != "unexpected", entry
    samples = _shard_samples(out)
    where = {}
    for key, members in samples.items():
        meta = json.loads(members["meta.json"])
        where[key] = (meta["source"], meta["record"])
    # Every record slot is a sample or a dead letter, once.
    seen = collections.Counter(where.values()) + collections.Counter((e["source"], e["record"]) for e in per_record)
    yielded, reported = _slots([*sorted(synth_inputs.iterdir()), *sorted(folder.iterdir())])
    assert set(seen) == yielded | reported and max(seen.values()) == 1
    # Every anchor the framing lets through is a sample; most mutants are dead letters.
    assert all(where.get(sid) == slot for sid, slot in anchors.items() if slot in yielded), anchors
    assert len(dead) >= len(MUTATORS)
    reference_samples = _shard_samples(reference)
    assert reference_samples and all(samples[key] == members for key, members in reference_samples.items())
