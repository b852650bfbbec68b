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


def featurize_record(rec: ScenarioRecord, config, split: str) -> EncodedSample:
    """Decodes, featurizes and encodes one record.

    Raises:
      RecordError: the record is not a usable Scenario (naming file, record and field).
    """
    from kraken.features import sample_from_scene
    from kraken.format import encode_members
    from kraken.womd.decode import scene_from_scenario_bytes

    scene = scene_from_scenario_bytes(rec.data, path=rec.source, record=rec.record)
    sample = sample_from_scene(scene, config, source=rec.source, record=rec.record, split=split)
    members = encode_members(sample)
    return EncodedSample(sample.scenario_id, rec.file_index, rec.record, members, sample_stats(sample, members), sample)


def decode_dead_letter(err: RecordError, rec: ScenarioRecord) -> dict:
    """The dead-letter entry of a record that is not a usable Scenario, with its scenario id
    when the bytes still show one."""
    from kraken.womd.decode import peek_scenario_id

    entry = dead_letter(err, "decode", path=rec.source, record=rec.record)
    entry["scenario_id"] = entry["scenario_id"] or peek_scenario_id(rec.data)
    return entry
