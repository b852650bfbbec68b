"""PlanShards and read_part: the framing scan, one task per shard, each shard's records and errors."""

from __future__ import annotations

import gzip

import apache_beam as beam
import pytest
from apache_beam.testing.test_pipeline import TestPipeline
from apache_beam.testing.util import assert_that, equal_to

from kraken.features import FeaturizeConfig
from pipelines.duplicates import SettleCopies
from pipelines.read import InputFile, PlanShards, match_inputs, read_part, scan_framing, shard_tasks
from pipelines.shard import plan_layout
from tests.helpers import make_scene, replace

pytestmark = pytest.mark.etl


def _records(n):
    from kraken.womd.encode import scenario_bytes_from_scene

    return [scenario_bytes_from_scene(replace(make_scene(11), scenario_id=f"s{i:015d}")) for i in range(n)]


@pytest.fixture
def files(tmp_path):
    from kraken.womd.tfrecord import record_frame, write_records

    records = _records(5)
    write_records(str(tmp_path / "a.tfrecord"), records[:3])
    write_records(str(tmp_path / "b.tfrecord.gz"), records[3:], compression="GZIP")
    framed = b"".join(record_frame(r) for r in records[:2])
    (tmp_path / "c.tfrecord").write_bytes(framed + record_frame(records[2])[:40])  # truncated third
    return match_inputs([str(tmp_path / "*")]), records


def test_match_inputs_sorts_and_rejects_empty_patterns(tmp_path, files):
    inputs, _ = files
    assert [f.path.rsplit("/", 1)[-1] for f in inputs] == ["a.tfrecord", "b.tfrecord.gz", "c.tfrecord"]
    assert [f.index for f in inputs] == [0, 1, 2]
    with pytest.raises(ValueError, match="matches no file"):
        match_inputs([str(tmp_path / "zzz*")])


def test_scan_framing_counts_slots_and_offsets(files, tmp_path):
    inputs, records = files
    a, b, c = (scan_framing(f) for f in inputs)
    assert a[0].slots == 3 and tuple(a[0].offsets) == (0, 16 + len(records[0]), 32 + len(records[0]) + len(records[1]))
    assert b[0].compression == "GZIP" and b[0].slots == 2 and len(b[0].offsets) == 0
    assert c[0].slots == 3 and not c[1]  # the truncated record holds a slot; the reader reports it
    missing = scan_framing(InputFile(9, str(tmp_path / "gone.tfrecord"), 0))
    assert missing[0].slots == 0 and missing[1][0].kind == "unreadable"


def _plan(inputs, scenes_per_shard, complete=frozenset()):
    framings = [scan_framing(f)[0] for f in inputs]
    return shard_tasks(plan_layout(framings, scenes_per_shard), {f.file.index: f.offsets for f in framings}, complete)


def test_shard_tasks_cut_at_shard_boundaries_and_leave_out_complete_shards(files):
    inputs, records = files
    tasks = _plan(inputs, 2)
    assert [(t.shard, [(p.file_index, p.first, p.count) for p in t.parts]) for t in tasks] == [
        (0, [(0, 0, 2)]),
        (1, [(0, 2, 1), (1, 0, 1)]),
        (2, [(1, 1, 1), (2, 0, 1)]),
        (3, [(2, 1, 2)]),
    ]
    assert tasks[1].parts[0].offset == 32 + len(records[0]) + len(records[1])
    assert tasks[1].parts[1].compression == "GZIP" and tasks[1].parts[1].offset == 0
    assert [t.shard for t in _plan(inputs, 2, frozenset({0, 3}))] == [1, 2]


def test_read_part_streams_each_shard_its_own_records_and_errors(files):
    inputs, records = files
    got, errors = {}, {}
    for task in _plan(inputs, 2):
        found: list = []
        got[task.shard] = [(r.file_index, r.record, r.data) for p in task.parts for r in read_part(p, found)]
        errors[task.shard] = [(e.kind, e.path.rsplit("/", 1)[-1], e.record) for e in found]
    assert got == {
        0: [(0, 0, records[0]), (0, 1, records[1])],
        1: [(0, 2, records[2]), (1, 0, records[3])],
        2: [(1, 1, records[4]), (2, 0, records[0])],
        3: [(2, 1, records[1])],
    }
    assert errors == {0: [], 1: [], 2: [], 3: [("truncated", "c.tfrecord", 2)]}


def test_a_bad_record_in_a_gzip_file_is_reported_by_its_own_shard_only(tmp_path):
    from kraken.womd.tfrecord import record_frame

    records = _records(4)
    frames = [record_frame(r) for r in records]
    frames[1] = frames[1][:-1] + bytes([frames[1][-1] ^ 0xFF])  # data CRC of record 1
    with gzip.open(tmp_path / "x.tfrecord.gz", "wb") as f:
        f.write(b"".join(frames))
    found: dict = {}
    for task in _plan(match_inputs([str(tmp_path / "*")]), 2):
        errors: list = []
        found[task.shard] = (
            [r.record for p in task.parts for r in read_part(p, errors)],
            [(e.kind, e.record) for e in errors],
        )
    assert found == {0: ([0], [("bad_crc", 1)]), 1: ([2, 3], [])}


@pytest.mark.parametrize("in_launcher", [False, True], ids=["in the pipeline", "in the launcher (Dask)"])
def test_plan_shards_gives_one_task_per_shard_still_to_write(files, tmp_path, in_launcher):
    inputs, _ = files
    gone = InputFile(len(inputs), str(tmp_path / "gone.tfrecord"), 10)
    with TestPipeline(runner="FnApiRunner") as p:
        out = p | PlanShards(
            [*inputs, gone],
            scenes_per_shard=2,
            settle=SettleCopies(FeaturizeConfig(), "training"),
            complete=frozenset({1}),
            in_launcher=in_launcher,
        )
        shards = out["tasks"] | beam.Map(lambda t: (t.shard, len(t.parts)))
        assert_that(shards, equal_to([(0, 1), (2, 2), (3, 1)]), label="CheckTasks")
        errors = out["file_errors"] | beam.Map(lambda e: (e["kind"], e["source"], e["record"]))
        assert_that(errors, equal_to([("unreadable", gone.path, None)]), label="CheckFileErrors")
        assert_that(out["layout"] | beam.Map(lambda lo: lo.num_shards), equal_to([4]), label="CheckLayout")


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("window", [24, 300, 1 << 16])
def test_the_planner_reads_each_records_scenario_id_in_any_field_order(seed, window, tmp_path, monkeypatch):
    """Top-level fields shuffled, unknown fields of every wire type added, the id anywhere: the
    framing scan finds the id the decoder finds, whatever window the walk reads in; a record
    too short to hold its id gives None, not an error."""
    import numpy as np

    from kraken.womd import records, wire
    from kraken.womd.decode import scene_from_scenario_bytes
    from kraken.womd.tfrecord import write_records

    monkeypatch.setattr(records, "_PEEK_WINDOW", window)
    rng = np.random.default_rng(seed)
    unknown = [
        b"\x98\x06" + wire.encode_varint(300),
        b"\xa1\x06" + bytes(8),
        b"\xad\x06" + bytes(4),
        b"\xb2\x06\x03abc",
    ]  # fields 99..102: varint, fixed64, fixed32, bytes
    records = []
    for data in _records(3):
        fields = [data[a:b] for a, b in _field_spans(data)] + unknown
        records.append(b"".join(fields[i] for i in rng.permutation(len(fields))))
    cut = records[0][: records[0].index(b"\x2a\x10s000000000000000") + 5]  # ends inside the id
    write_records(str(tmp_path / "x.tfrecord"), [*records, cut])
    (framing,) = [scan_framing(f)[0] for f in match_inputs([str(tmp_path / "x.tfrecord")])]
    assert framing.scenario_ids() == (*(scene_from_scenario_bytes(r).scenario_id for r in records), None)


def _field_spans(data: bytes):
    """(start, end) of each top-level field, header included."""
    from kraken.womd import wire

    pos = 0
    while pos < len(data):
        *_, nxt = wire.next_field(data, pos, len(data))
        yield pos, nxt
        pos = nxt
