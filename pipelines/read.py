"""PlanShards and read_part: WOMD TFRecord files -> shard tasks -> their records, streaming.

How the read is laid out (shard assignment: pipelines/shard.py):

1. `match_inputs` (at construction, in the launcher) expands the patterns with Beam's
   FileSystems and sorts the paths: a file's index is its position in that sorted list.
2. `ScanRecordFraming` reads only the framing of each file (12-byte headers, then a seek past
   the data) and gives the byte offset of every record: one cheap pass, no decoding. It also
   reads each record's scenario id (a Scenario's top-level field 5: the walk seeks over the
   fields before it, so it touches the bytes up to the id, not the rest of the record; a
   tf.Example's `scenario/id` feature from the whole record).
3. `PlanShardLayout` turns the per-file record counts into a `ShardLayout`: record r of file f
   has the global index start[f] + r, and global index g belongs to shard g // scenes_per_shard.
   That is a pure function of the input bytes, whatever the runner or worker count. From the
   ids it finds those claimed by more than one record (pipelines.shard.find_id_groups), wherever
   they are.
4. `SettleCopies` reads the copies of each such id, spread over the workers, and decides which
   is kept: the first in input order that decodes and featurizes (pipelines.duplicates).
5. `MakeShardTasks` cuts the files at shard boundaries into one `ShardTask` per shard (its
   `FilePart`s: file, byte offset, first record, count), leaving out the shards that are
   already complete (resume); each task gets its shard's verdicts on copies, and
   `DistributeShardTasks` spreads them over the workers. A copy left out keeps its slot and
   becomes a dead letter in its shard. (With `--plan launcher`, the default on Beam's Dask
   runner, steps 2-5 run in the launcher instead: see PlanShards' in_launcher.)
6. The worker that builds a shard (pipelines/build.py) seeks to each part's offset and streams
   its records with `read_part`, one in memory at a time.

A file that cannot be opened is reported on the file_errors output; a record with a bad CRC or
a truncated one is reported by `read_part` and ends in its shard's dead letters. GZIP files
cannot be entered at an offset: each part of one is read from the start of the stream.
"""

from __future__ import annotations

import array
import dataclasses
import os
import struct
import zlib
from collections.abc import Iterable, Iterator

import apache_beam as beam
import numpy as np
from apache_beam.io.filesystems import FileSystems
from apache_beam.metrics import Metrics

from kraken.errors import RecordError, UserError
from kraken.paths import is_remote
from kraken.womd import records
from kraken.womd.records import record_format
from kraken.womd.tfrecord import detect_compression, masked_crc, open_for_reading, read_records
from pipelines.shard import ShardLayout, find_id_groups, plan_layout

__all__ = [
    "InputFile",
    "FileFraming",
    "FilePart",
    "ShardTask",
    "Duplicate",
    "FailedCopy",
    "IdGroup",
    "ScenarioRecord",
    "match_inputs",
    "scan_framing",
    "pack_ids",
    "unpack_ids",
    "shard_tasks",
    "id_groups",
    "with_copies",
    "read_part",
    "dead_letter",
    "PlanShards",
    "METRICS_NAMESPACE",
]

METRICS_NAMESPACE = "kraken"
_HEADER = struct.Struct("<QI")
_FOOTER_SIZE = 4


@dataclasses.dataclass(frozen=True)
class InputFile:
    """One matched input file.

    Attributes:
      index: position in the sorted list of all inputs.
      path: absolute local path or URL (gs://...).
      size: bytes, as FileSystems reports it.
    """

    index: int
    path: str
    size: int


@dataclasses.dataclass(frozen=True)
class FileFraming:
    """What the framing scan found in one file.

    Every file's framing meets every other's in one place (the layout step), so at 100k records
    it is kept packed: an int per record in one array and the ids in one bytes object, not a
    Python object per record (11 MB of them a copy at 100k records, against 2.5 MB packed).

    Attributes:
      file: the input file.
      compression: None or "GZIP".
      slots: record positions the reader will meet: complete records, plus one for a record
        the framing breaks at (bad length CRC, truncation), which is reported when read.
      offsets: byte offset of each slot's header (array of int64); empty for GZIP (no seeking
        into a stream).
      packed_ids: each slot's scenario id (`pack_ids`); `scenario_ids()` unpacks them.
    """

    file: InputFile
    compression: str | None
    slots: int
    offsets: array.array = dataclasses.field(default_factory=lambda: array.array("q"))
    packed_ids: bytes = b""

    def scenario_ids(self) -> tuple[str | None, ...]:
        """Each slot's scenario id, None where it cannot be read (the record fails later)."""
        return unpack_ids(self.packed_ids)

    def __reduce__(self):
        # Pickled (between workers and, on the local runner, through the launcher, which holds
        # several copies of each PCollection it buffers) a framing travels compressed: offsets
        # as record lengths, then ids, zlib'd: 11-14 bytes a record with 16-hex-digit ids, against 25.
        lengths = np.diff(np.frombuffer(self.offsets, dtype=np.int64), prepend=0)
        return _framing_from_wire, (
            self.file,
            self.compression,
            self.slots,
            zlib.compress(lengths.tobytes(), 1),
            zlib.compress(self.packed_ids, 1),
        )


def _framing_from_wire(file: InputFile, compression: str | None, slots: int, lengths: bytes, ids: bytes) -> FileFraming:
    offsets = array.array("q", np.cumsum(np.frombuffer(zlib.decompress(lengths), dtype=np.int64)).tobytes())
    return FileFraming(file, compression, slots, offsets, zlib.decompress(ids))


# Neither byte occurs in UTF-8, so ids of any content (the empty one included) pack unambiguously.
_ID_SEPARATOR, _NO_ID = b"\xfe", b"\xff"


def pack_ids(ids: Iterable[str | None]) -> bytes:
    """Scenario ids (None: unreadable) as one bytes object."""
    return _ID_SEPARATOR.join(_NO_ID if sid is None else sid.encode("utf-8") for sid in ids)


def unpack_ids(packed: bytes) -> tuple[str | None, ...]:
    if not packed:
        return ()
    return tuple(None if b == _NO_ID else b.decode("utf-8") for b in packed.split(_ID_SEPARATOR))


@dataclasses.dataclass(frozen=True)
class FilePart:
    """A run of consecutive records of one file, all in one shard.

    Attributes:
      file_index, path, compression: the file.
      offset: byte offset of the first record's header (0 for GZIP: read from the start).
      first, count: the records (indices in the file).
    """

    file_index: int
    path: str
    compression: str | None
    offset: int
    first: int
    count: int


@dataclasses.dataclass(frozen=True)
class IdGroup:
    """The records whose framing claims one scenario id, in input order, and each one's shard.
    Which copy is kept is settled by reading them (pipelines.duplicates)."""

    scenario_id: str
    copies: tuple[FilePart, ...]  # one record each (count 1)
    shards: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class Duplicate:
    """A readable copy of a scenario id after the copy that is kept (the first, in input order,
    that decodes and featurizes: pipelines.duplicates).

    Attributes:
      file_index, path, record: this copy.
      scenario_id: the id.
      kept_path, kept_record: the copy that is kept.
      identical: this copy's bytes equal the kept copy's (else it is other content under the
        same id, e.g. another dataset version of the scenario).
    """

    file_index: int
    path: str
    record: int
    scenario_id: str
    kept_path: str
    kept_record: int
    identical: bool

    def dead_letter(self) -> dict:
        what = (
            "a byte-identical copy"
            if self.identical
            else "a copy that differs in content (another version of the scenario?)"
        )
        err = RecordError(
            "duplicate",
            f"this scenario id is kept from {self.kept_path} record {self.kept_record}, the first copy in input "
            f"order that decodes and featurizes; this record, at {self.path} record {self.record}, is {what} "
            "and is left out",
            path=self.path,
            record=self.record,
            field="scenario_id",
            scenario_id=self.scenario_id,
        )
        return {
            **dead_letter(err, "plan"),
            "identical": self.identical,
            "kept_copy": {"source": self.kept_path, "record": self.kept_record},
        }


@dataclasses.dataclass(frozen=True)
class FailedCopy:
    """A copy of a scenario id that fails to decode or featurize, before the copy that is kept:
    it is dead-lettered with its own kind, and its entry names the kept copy."""

    file_index: int
    record: int
    kept_path: str
    kept_record: int


@dataclasses.dataclass(frozen=True)
class ShardTask:
    """Everything needed to build one shard: its number, the parts of the inputs it holds, in
    input order, which of their records are duplicates, and which are failing copies of an id
    kept elsewhere. A few hundred bytes: this, not the records, is what moves between workers."""

    shard: int
    parts: tuple[FilePart, ...]
    duplicates: tuple[Duplicate, ...] = ()
    failed_copies: tuple[FailedCopy, ...] = ()


def with_copies(task: ShardTask, verdicts: Iterable) -> ShardTask:
    """`task` with the settled copies (pipelines.duplicates) that fall in its shard, in input order."""
    verdicts = sorted(verdicts, key=lambda v: (v.file_index, v.record))
    return dataclasses.replace(
        task,
        duplicates=tuple(v for v in verdicts if isinstance(v, Duplicate)),
        failed_copies=tuple(v for v in verdicts if isinstance(v, FailedCopy)),
    )


@dataclasses.dataclass(frozen=True)
class ScenarioRecord:
    """One raw record: where it came from and its bytes (a serialized Scenario, we hope)."""

    source: str
    file_index: int
    record: int
    data: bytes


def dead_letter(err: RecordError, stage: str, *, path: str | None = None, record: int | None = None) -> dict:
    """The dead-letter entry of a failed record or file (plain JSON types only)."""
    return {
        "source": err.path if err.path is not None else path,
        "record": err.record if err.record is not None else record,
        "scenario_id": err.scenario_id,
        "kind": err.kind,
        "field": err.field,
        "message": str(err),
        "stage": stage,
    }


def match_inputs(patterns: Iterable[str]) -> list[InputFile]:
    """Expands file patterns (local globs or URLs) into the sorted, de-duplicated input list.

    Raises:
      ValueError: a pattern matches no file (a typo must not silently give an empty dataset).
    """
    patterns = [str(p) for p in patterns]
    if not patterns:
        raise UserError("input should name at least one file pattern, got none")
    found: dict[str, int] = {}
    for pattern, result in zip(patterns, FileSystems.match(patterns)):
        if not result.metadata_list:
            raise UserError(f"input pattern {pattern!r} matches no file")
        for meta in result.metadata_list:
            path = os.path.abspath(meta.path) if not is_remote(meta.path) else meta.path
            found[path] = meta.size_in_bytes
    return [InputFile(i, path, found[path]) for i, path in enumerate(sorted(found))]


def scan_framing(file: InputFile) -> tuple[FileFraming, list[RecordError]]:
    """Reads the framing of one file: record offsets without reading (or checking) the data.

    Returns:
      The framing, and file-level errors (an unreadable file: no record index). Errors at a
      record (bad length CRC, truncation) are not returned: they take a slot and the reader
      reports them in their shard, exactly as `read_records` sees them.
    """
    try:
        raw = open_for_reading(file.path)
    except (OSError, ValueError) as err:
        return FileFraming(file, None, 0), [RecordError("unreadable", f"cannot open: {err}", path=file.path)]
    with raw:
        try:
            head = raw.read(2)
        except OSError as err:
            return FileFraming(file, None, 0), [RecordError("unreadable", f"cannot read: {err}", path=file.path)]
        compression = detect_compression(file.path, head)
        if compression == "GZIP":
            # No offsets into a gzip stream: count the slots by reading it through.
            errors: list[RecordError] = []
            ids: list[str | None] = []
            for rec in read_records(
                file.path, compression="GZIP", verify=False, handler=errors.append, opener=open_for_reading
            ):
                ids.append(records.peek_scenario_id(rec.data))
            ids.extend(None for e in errors if e.record is not None)
            return FileFraming(file, "GZIP", len(ids), packed_ids=pack_ids(ids)), [
                e for e in errors if e.record is None
            ]
        raw.seek(0)
        offsets = array.array("q")
        ids: list[str | None] = []
        pos = 0
        try:
            while True:
                header = raw.read(_HEADER.size)
                if not header:
                    break
                offsets.append(pos)
                ids.append(None)
                if len(header) < _HEADER.size:
                    break  # truncated header: the reader reports it
                length, length_crc = _HEADER.unpack(header)
                end = pos + _HEADER.size + length + _FOOTER_SIZE
                if masked_crc(header[:8]) != length_crc or end > file.size:
                    break  # broken framing / truncated data: one slot, reported when read
                ids[-1] = _record_id(raw, pos + _HEADER.size, length)
                pos = end
                raw.seek(pos)
        except OSError as err:
            return FileFraming(file, None, 0), [RecordError("unreadable", f"cannot read: {err}", path=file.path)]
        return FileFraming(file, None, len(offsets), offsets, pack_ids(ids)), []


def _record_id(raw, start: int, length: int) -> str | None:
    """The scenario id of the record at [start, start + length) of `raw`, of either format: a
    Scenario's by the header walk (kraken.womd.records.peek_scenario_id_at), a tf.Example's
    (`scenario/id`, a feature of a map with no order to walk by) from the whole record."""
    raw.seek(start)
    if record_format(raw.read(min(length, 16)), length) == "tf_example":
        raw.seek(start)
        return records.peek_scenario_id(raw.read(length))
    return records.peek_scenario_id_at(raw, start, length)


def shard_tasks(
    layout: ShardLayout, offsets: dict[int, tuple[int, ...]], complete: frozenset = frozenset()
) -> list[ShardTask]:
    """One task per shard still to write: its parts of each input file (records cut at shard
    boundaries), leaving out complete shards.

    Args:
      layout: the shard layout.
      offsets: file index -> record offsets (FileFraming.offsets; empty for GZIP files).
      complete: shard numbers already written (their records are not read again).
    """
    tasks = []
    for shard in range(layout.num_shards):
        if shard in complete:
            continue
        parts = [_file_part(layout, offsets, f, first, count) for f, first, count in layout.shard_files(shard)]
        tasks.append(ShardTask(shard, tuple(parts)))
    return tasks


def id_groups(
    layout: ShardLayout,
    framings: Iterable[FileFraming],
    offsets: dict[int, tuple[int, ...]],
    complete: frozenset = frozenset(),
) -> list[IdGroup]:
    """The ids claimed by more than one record (pipelines.shard.find_id_groups), each with its
    records as one-record parts, leaving out groups that lie wholly in complete shards."""
    groups = []
    for sid, copies in find_id_groups(framings):
        shards = tuple(layout.shard_of(f, record) for f, record in copies)
        if set(shards) <= complete:
            continue
        groups.append(IdGroup(sid, tuple(_file_part(layout, offsets, f, record, 1) for f, record in copies), shards))
    return groups


def _file_part(layout: ShardLayout, offsets: dict, f: int, first: int, count: int) -> FilePart:
    path, compression, _ = layout.files[f]
    return FilePart(f, path, compression, 0 if compression == "GZIP" else offsets[f][first], first, count)


def read_part(part: FilePart, errors: list) -> Iterator[ScenarioRecord]:
    """Streams the records of one part (one record in memory at a time); its bad records go to
    `errors` as RecordErrors located at their file and record.

    A GZIP stream cannot be entered at an offset: it is read from its start and the records
    before the part are skipped (their errors are reported by their own shard).
    """
    found: list[RecordError] = []
    if part.compression == "GZIP":
        end = part.first + part.count
        for rec in read_records(part.path, compression="GZIP", handler=found.append, opener=open_for_reading):
            if rec.index >= end:
                break
            if rec.index >= part.first:
                yield ScenarioRecord(part.path, part.file_index, rec.index, rec.data)
        for err in found:
            # A broken gzip stream (no record) was reported by the framing scan already.
            if err.record is not None and part.first <= err.record < end:
                errors.append(err)
        return

    def opener(path):
        raw = open_for_reading(path)
        raw.seek(part.offset)
        return raw

    # Indices count slots from the part's offset: a record that fails its data CRC takes one.
    for rec in read_records(part.path, compression=None, handler=found.append, opener=opener):
        if rec.index >= part.count:
            break
        yield ScenarioRecord(part.path, part.file_index, part.first + rec.index, rec.data)
        if rec.index == part.count - 1:
            break
    for err in found:
        if err.record is None:
            # The file could not be read now although the scan could: report it at the part's start.
            errors.append(err.located(record=part.first))
        elif err.record < part.count:
            errors.append(err.located(record=part.first + err.record))


class _PlanFn(beam.CombineFn):
    """Every file's framing -> (ShardLayout, the ShardTasks of the shards still to write, the
    IdGroups of the ids claimed by more than one record).

    The framing (an offset and an id per record) meets here and goes no further: what leaves is
    per file and per shard. On the local runner every PCollection passes through the launcher,
    whose peak RSS grows with what it buffers: with the offsets in the layout output (which
    three steps read) and the framing pickled raw, 100k small records cost it ~27 MiB over an
    empty plan; now ~4, with the launcher's mmap threshold fixed (pipelines.worker). Figures:
    docs/BENCHMARKS.md, "Bookkeeping: 100,000 small scenes, every target met".
    """

    def __init__(self, scenes_per_shard: int, complete: frozenset):
        self._scenes_per_shard = scenes_per_shard
        self._complete = complete

    def create_accumulator(self):
        return []

    def add_input(self, acc, framing):
        acc.append(framing)
        return acc

    def merge_accumulators(self, accs):
        return [f for acc in accs for f in acc]

    def extract_output(self, acc):
        layout = plan_layout(acc, self._scenes_per_shard)
        offsets = {f.file.index: f.offsets for f in acc}
        return (
            layout,
            tuple(shard_tasks(layout, offsets, self._complete)),
            tuple(id_groups(layout, acc, offsets, self._complete)),
        )


class ScanFramingFn(beam.DoFn):
    """InputFile -> (FileFraming, dead-letter entries of the file: an unreadable one has one).

    One output, not a tagged second one for the errors: the Dask runner cannot split tagged
    outputs (it hands both to every consumer)."""

    def __init__(self):
        self._files = Metrics.counter(METRICS_NAMESPACE, "input_files")
        self._unreadable = Metrics.counter(METRICS_NAMESPACE, "errors_unreadable")

    def process(self, file: InputFile):
        framing, entries = _scan_with_dead_letters(file)
        self._files.inc()
        self._unreadable.inc(len(entries))
        yield framing, entries


def _scan_with_dead_letters(file: InputFile) -> tuple[FileFraming, list[dict]]:
    framing, errors = scan_framing(file)
    return framing, [dead_letter(err, "read", path=file.path) for err in errors]


class PlanShards(beam.PTransform):
    """Input files -> {"tasks": ShardTask (distributed over the workers), "file_errors": entry,
    "layout": the ShardLayout}. Reads only the framing of the inputs, and the records of ids that
    more than one record claims (to settle which copy is kept).

    Args:
      files: the sorted inputs (`match_inputs`).
      scenes_per_shard: records per shard.
      settle: IdGroup -> [(shard, Duplicate or FailedCopy)], the verdicts on its copies
        (pipelines.duplicates.SettleCopies); applied to the groups on the workers, and its
        verdicts joined to their shards' tasks.
      complete: shard numbers already written; they get no task.
      in_launcher: scan, plan and settle in the launcher while the pipeline is built, and Create
        the tasks (one element each).
        For Beam's Dask runner, which repartitions nothing: its Reshuffle is a no-op and its
        GroupByKey keeps the partition count, so tasks made inside the pipeline after the
        global plan all sit in one Dask partition, and one worker builds every shard. Created
        with --dask_partition_size=1 (pipelines.preprocess.pipeline_options), each task is
        its own partition, which the scheduler spreads over the workers. Same plan, same bytes.
    """

    def __init__(
        self,
        files: list[InputFile],
        scenes_per_shard: int,
        settle,
        complete: frozenset = frozenset(),
        in_launcher: bool = False,
    ):
        super().__init__()
        if scenes_per_shard < 1:
            raise ValueError(f"scenes_per_shard should be >= 1, got {scenes_per_shard}")
        self._files = list(files)
        self._scenes_per_shard = scenes_per_shard
        self._settle = settle
        self._complete = frozenset(complete)
        self._in_launcher = in_launcher

    def expand(self, pbegin):
        if self._in_launcher:
            return self._planned_here(pbegin)
        scanned = (
            pbegin | "CreateFileList" >> beam.Create(self._files) | "ScanRecordFraming" >> beam.ParDo(ScanFramingFn())
        )
        file_errors = scanned | "TakeFileErrors" >> beam.FlatMap(lambda scan: scan[1])
        plan = (
            scanned
            | "TakeFraming" >> beam.Map(lambda scan: scan[0])
            | "PlanShardLayout"
            >> beam.CombineGlobally(_PlanFn(self._scenes_per_shard, self._complete)).without_defaults()
        )
        layout = plan | "TakeLayout" >> beam.Map(lambda plan: plan[0])
        verdicts = (
            plan
            | "TakeIdGroups" >> beam.FlatMap(lambda plan: plan[2])
            | "DistributeIdGroups" >> beam.Reshuffle()
            | "SettleCopies" >> beam.FlatMap(self._settle)
        )
        tasks = (
            {
                "task": plan | "MakeShardTasks" >> beam.FlatMap(lambda plan: [(t.shard, t) for t in plan[1]]),
                "verdicts": verdicts,
            }
            | "JoinVerdictsToShards" >> beam.CoGroupByKey()
            | "AttachVerdicts"
            >> beam.FlatMap(lambda kv: [with_copies(task, kv[1]["verdicts"]) for task in kv[1]["task"]])
            | "DistributeShardTasks" >> beam.Reshuffle()
        )
        return {"tasks": tasks, "file_errors": file_errors, "layout": layout}

    def _planned_here(self, pbegin):
        framings, file_errors = [], []
        for file in self._files:
            framing, entries = _scan_with_dead_letters(file)
            framings.append(framing)
            file_errors += entries
        layout, tasks, groups = _PlanFn(self._scenes_per_shard, self._complete).extract_output(framings)
        verdicts: dict[int, list] = {}
        for group in groups:
            for shard, verdict in self._settle(group):
                verdicts.setdefault(shard, []).append(verdict)
        tasks = [with_copies(task, verdicts.get(task.shard, ())) for task in tasks]
        return {
            "tasks": pbegin | "CreateShardTasks" >> beam.Create(tasks),
            "file_errors": pbegin | "CreateFileErrors" >> beam.Create(file_errors),
            "layout": pbegin | "CreateLayout" >> beam.Create([layout]),
        }
