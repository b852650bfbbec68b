"""Decode, featurize and encode one record: ScenarioRecord -> EncodedSample, or its dead letter.

A featurized record goes straight to the shard writers (pipelines/write.py): the tar gets its
encoded members, the Zarr store its arrays; nothing is kept once both have it.
"""

from __future__ import annotations

import dataclasses

from kraken.errors import RecordError
from pipelines.read import ScenarioRecord, dead_letter
from pipelines.stats import sample_stats

__all__ = ["EncodedSample", "featurize_record", "decode_dead_letter"]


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


def featurize_record(rec: ScenarioRecord, config, split: str, input_format: str = "scenario",
                     auto: bool = False, decode_stats: dict | None = None) -> EncodedSample:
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
    from kraken.womd.records import absent_channels, scene_from_record

    decode_stats = {} if decode_stats is None else decode_stats
    scene = scene_from_record(rec.data, input_format, path=rec.source, record=rec.record, auto=auto,
                              stats=decode_stats)
    sample = sample_from_scene(scene, config, source=rec.source, record=rec.record, split=split,
                               input_format=input_format, absent_channels=absent_channels(input_format))
    members = encode_members(sample)
    stats = sample_stats(sample, members)
    stats["slow_decodes"] = int(decode_stats["slow_messages"] > 0)
    return EncodedSample(sample.scenario_id, rec.file_index, rec.record, members, stats, sample)


def decode_dead_letter(err: RecordError, rec: ScenarioRecord) -> dict:
    """The dead-letter entry of a record that is not a usable Scenario, with its scenario id
    when the bytes still show one."""
    from kraken.womd.records import peek_scenario_id

    entry = dead_letter(err, "decode", path=rec.source, record=rec.record)
    entry["scenario_id"] = entry["scenario_id"] or peek_scenario_id(rec.data)
    return entry
