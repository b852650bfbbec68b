"""Decode, featurize and encode one record: ScenarioRecord -> EncodedSample, or its dead letter.

A featurized record goes straight to the shard writers (pipelines/write.py): the tar gets its
encoded members, the Zarr store its arrays; nothing is kept once both have it.
"""

from __future__ import annotations

import dataclasses

from kraken.errors import RecordError
from pipelines.read import ScenarioRecord, dead_letter
from pipelines.stats import sample_stats

__all__ = ["EncodedSample", "featurize_record", "check_split", "check_scenario_id", "decode_dead_letter"]


@dataclasses.dataclass(frozen=True)
class EncodedSample:
    """One featurized scene as the shard writers need it.

    Attributes:
      key: the WebDataset key (the scenario id).
      file_index, record: where it came from.
      members: member suffix -> bytes (kraken.format.encode_members), for the tar.
      stats: the scene's statistics accumulator (pipelines.stats.sample_stats).
      sample: the kraken.format.Sample itself, for the Zarr store (arrays, not bytes).
    """

    key: str
    file_index: int
    record: int
    members: dict
    stats: dict
    sample: object


def featurize_record(
    rec: ScenarioRecord,
    config,
    split: str,
    input_format: str = "scenario",
    auto: bool = False,
    decode_stats: dict | None = None,
) -> EncodedSample:
    """Decodes, featurizes and encodes one record.

    Args:
      input_format: "scenario" or "tf_example", the format of the record's file.
      auto: that format was detected from the file's first record (kraken.womd.records).
      decode_stats: optional dict the decoder fills, also when it fails ("slow_messages": the
        messages it decoded on its pure-Python path, 0 for any well-formed record).

    Raises:
      RecordError: the record is not a usable scene (naming file, record and field).
    """
    from kraken.features import sample_from_scene
    from kraken.format import encode_members
    from kraken.womd.records import absent_channels, absent_map_fields, scene_from_record

    decode_stats = {} if decode_stats is None else decode_stats
    scene = scene_from_record(rec.data, input_format, path=rec.source, record=rec.record, auto=auto, stats=decode_stats)
    check_split(scene, split, path=rec.source, record=rec.record)
    check_scenario_id(scene, rec)
    sample = sample_from_scene(
        scene,
        config,
        source=rec.source,
        record=rec.record,
        split=split,
        input_format=input_format,
        absent_channels=absent_channels(input_format),
        absent_map_fields=absent_map_fields(input_format),
    ).sparse()  # the form the tar, the Zarr store and the statistics all take
    members = encode_members(sample)
    stats = sample_stats(sample, members)
    stats["slow_decodes"] = int(decode_stats["slow_messages"] > 0)
    return EncodedSample(sample.scenario_id, rec.file_index, rec.record, members, stats, sample)


def check_split(scene, split: str, *, path: str | None = None, record: int | None = None) -> None:
    """Refuses a scene whose shape is that of another split.

    Training and validation samples need future steps (the targets); testing records have
    none. A testing record in a training or validation run, or a record with a future in a
    testing run, is a `split_mismatch`: its shard's other samples would disagree with it, and
    what it is meant to be (input or target) is not what the run makes. A testing run does
    not drop the future to keep it: a testing output feeds challenge submissions, whose
    scenario ids must be exactly the testing split's, and a record with a future in it means
    the inputs were mixed up (a glob across split folders); predictions on validation data
    come from a validation output (the predictor ignores the future).

    Raises:
      RecordError: kind "split_mismatch", field "timestamps_seconds".
    """
    steps, current = scene.num_steps, scene.current_time_index
    future = steps - current - 1
    wants_future = split != "testing"
    if (future > 0) == wants_future:
        return
    if wants_future:
        reason = (
            f"{steps} steps with the current step at index {current}: no future steps, the shape of a "
            f"testing record; a {split} sample needs the future as its target"
        )
    else:
        reason = (
            f"{steps} steps with the current step at index {current}: {future} future steps, the shape of "
            "a training or validation record; a testing sample has none (give testing files, or run "
            "with --split validation)"
        )
    raise RecordError(
        "split_mismatch", reason, path=path, record=record, field="timestamps_seconds", scenario_id=scene.scenario_id
    )


def check_scenario_id(scene, rec: ScenarioRecord) -> None:
    """Refuses a record whose decoded scenario id is not the one the planner read from it.

    The planner groups the copies of an id by the id its framing scan reads (the first
    scenario_id field of a Scenario: kraken.womd.records.peek_scenario_id), and the decoder
    takes the last, as protobuf does; a record that holds the field twice with two values could
    otherwise be kept under one id while the copies of the other are never compared with it.

    Raises:
      RecordError: kind "not_a_scenario", field "scenario_id".
    """
    from kraken.womd.records import peek_scenario_id

    claimed = peek_scenario_id(rec.data)
    if claimed == scene.scenario_id:
        return
    what = (
        f"its first scenario_id field says {claimed!r} and its last {scene.scenario_id!r}"
        if claimed is not None
        else f"the decoder reads {scene.scenario_id!r} but the id cannot be read from its fields in order"
    )
    raise RecordError(
        "not_a_scenario",
        f"the scenario id is ambiguous: {what}; a Scenario has one scenario_id",
        path=rec.source,
        record=rec.record,
        field="scenario_id",
        scenario_id=scene.scenario_id,
    )


def decode_dead_letter(err: RecordError, rec: ScenarioRecord) -> dict:
    """The dead-letter entry of a record that is not a usable Scenario, with its scenario id
    when the bytes still show one."""
    from kraken.womd.records import peek_scenario_id

    entry = dead_letter(err, "decode", path=rec.source, record=rec.record)
    entry["scenario_id"] = entry["scenario_id"] or peek_scenario_id(rec.data)
    return entry
