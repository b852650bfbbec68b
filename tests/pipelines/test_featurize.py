"""featurize_record and decode_dead_letter: good records become encoded samples, bad ones dead
letters that name the file, record, scenario and reason."""

from __future__ import annotations

import numpy as np
import pytest

from kraken.errors import RecordError
from pipelines.featurize import decode_dead_letter, featurize_record
from pipelines.read import ScenarioRecord
from tests.helpers import make_scene, replace

pytestmark = pytest.mark.etl


def _record(scene, record):
    from kraken.womd.encode import scenario_bytes_from_scene

    return ScenarioRecord("/in/x.tfrecord", 0, record, scenario_bytes_from_scene(scene))


def _dead(rec):
    from kraken.features import FeaturizeConfig

    with pytest.raises(RecordError) as info:
        featurize_record(rec, FeaturizeConfig(), "validation")
    return decode_dead_letter(info.value, rec)


def test_a_good_record_becomes_its_encoded_sample():
    from kraken.features import FeaturizeConfig
    from kraken.format import decode_members

    scene = make_scene()
    sample = featurize_record(_record(scene, 4), FeaturizeConfig(), "validation")
    assert (sample.key, sample.file_index, sample.record, sample.stats["scenes"]) == (scene.scenario_id, 0, 4, 1)
    decoded = decode_members(sample.members)
    assert decoded.meta["split"] == "validation" and decoded.meta["record"] == 4


def test_bad_records_become_dead_letters_naming_file_record_scenario_and_field():
    scene = make_scene()
    x = scene.tracks.x.copy()
    x[1, 50] = np.nan
    nan = _dead(_record(replace(scene, tracks=replace(scene.tracks, x=x), scenario_id="nanscene00000000"), 1))
    assert (nan["source"], nan["record"], nan["kind"], nan["scenario_id"], nan["stage"]) == (
        "/in/x.tfrecord",
        1,
        "non_finite",
        "nanscene00000000",
        "decode",
    )
    assert "tracks[1].states[50].center_x" in nan["message"] and "/in/x.tfrecord" in nan["message"]
    garbage = _dead(ScenarioRecord("/in/x.tfrecord", 0, 2, b"\x08\x01 not a scenario"))
    assert (garbage["record"], garbage["kind"], garbage["scenario_id"]) == (2, "not_a_scenario", None)


@pytest.mark.parametrize("num_steps, current", [(11, 10), (91, 10), (12, 10), (1, 0), (20, 19), (20, 5)])
def test_a_record_whose_shape_is_another_splits_is_a_split_mismatch(num_steps, current):
    """Training and validation need future steps, testing has none: the rule is by shape, for any
    step count and current index, in both directions."""
    from kraken.features import FeaturizeConfig

    scene = make_scene(num_steps)
    scene = replace(scene, current_time_index=current, scenario_id="shape00000000000")
    has_future = num_steps > current + 1
    for split in ("training", "validation", "testing"):
        rec = _record(scene, 3)
        if has_future == (split != "testing"):
            assert featurize_record(rec, FeaturizeConfig(), split).key == "shape00000000000"
            continue
        with pytest.raises(RecordError) as info:
            featurize_record(rec, FeaturizeConfig(), split)
        entry = decode_dead_letter(info.value, rec)
        assert (entry["kind"], entry["field"], entry["record"], entry["scenario_id"]) == (
            "split_mismatch",
            "timestamps_seconds",
            3,
            "shape00000000000",
        )
        assert f"{num_steps} steps" in entry["message"] and "/in/x.tfrecord" in entry["message"]
