"""BuildShards: ShardTask -> the shard's files and summary, one shard at a time per worker.

For each task the worker reads the shard's records (pipelines.read.read_part), decodes,
featurizes and encodes each one (pipelines.featurize.featurize_record) and writes the shard
(pipelines.write.write_shard). Bad records end in the shard's dead letters with their stage;
so do the records the planner marked as duplicates (they are read, never decoded); a failing
copy of an id whose good copy is kept elsewhere says which (`kept_copy`).

Why one step per shard and not read | decode | GroupByKey(shard) | write: the only data that
then crosses workers are the tasks (bytes) and the summaries (kilobytes), never the samples.
A worker featurizes one scene at a time, whatever the input or shard size, and writes it to the
tar before the next record is read; the Zarr store keeps the shard's arrays until its end
(padded to its largest sample: ~0.5 MB a realistic scene, so a worker's peak RSS grows with
--scenes-per-shard, +55 MiB at 128). With a GroupByKey of samples the local
runners hold every grouped sample in the launcher and in the workers' input queues: measured,
worker peak RSS grew from 253 to 330 MiB and the launcher's from 225 to 471 MiB between 200 and
2,000 scenes. On Dataflow the grouping would also shuffle every sample. Parallelism is by
shard, so a run needs a few shards per worker (2,000 scenes at 256 a shard: 8 shards).
"""

from __future__ import annotations

import json
from collections.abc import Iterator

import apache_beam as beam
from apache_beam.io.filesystems import FileSystems
from apache_beam.metrics import Metrics

from kraken.errors import RecordError
from kraken.format.manifest import compact_summary
from pipelines.featurize import decode_dead_letter, featurize_record
from pipelines.read import METRICS_NAMESPACE, ShardTask, dead_letter, read_part
from pipelines.write import check_formats, read_text, summary_path, write_shard

__all__ = ["BuildShardFn", "BuildShards"]


class BuildShardFn(beam.DoFn):
    """ShardTask -> the shard's summary (a dict, compacted: kraken.format.manifest.compact_summary), after
    writing its files; a shard whose summary
    exists already (a retried bundle, a resumed run) is neither read nor written again.

    A record that raises anything but a RecordError while it is decoded or featurized (a bug,
    or an input nobody anticipated) becomes a dead letter of kind "unexpected" with the
    exception in its message: one record must not stop a run, and the summary's error counts
    keep it from being silent. Errors writing the shard are not caught (pipelines/write.py).
    """

    def __init__(
        self, output: str, split: str, formats: tuple[str, ...], attrs: dict, config, input_format: str = "auto"
    ):
        self._output = output
        self._input_format = input_format
        self._split = split
        self._formats = check_formats(formats)
        self._attrs = dict(attrs)
        self._config = config
        counter = lambda name: Metrics.counter(METRICS_NAMESPACE, name)  # noqa: E731
        self._records = counter("records_read")
        self._bytes_read = counter("bytes_read")
        self._ok = counter("scenes_written")
        self._failed = counter("scenes_failed")
        self._written = counter("shards_written")
        self._skipped = counter("shards_skipped")
        self._bytes_written = counter("bytes_written")
        self._agents = Metrics.distribution(METRICS_NAMESPACE, "agents_per_scene")
        # Records the decoder read on its pure-Python path: malformed ones, or a valid layout
        # the vectorised path missed (a slow input shows here).
        self._slow = counter("records_decoded_slowly")

    def setup(self):
        from pipelines.worker import prepare_process, reuse_freed_memory

        prepare_process()
        reuse_freed_memory()

    def process(self, task: ShardTask):
        done = summary_path(self._output, self._split, task.shard)
        if FileSystems.exists(done):
            self._skipped.inc()
            yield compact_summary(json.loads(read_text(done)))
            return
        summary = write_shard(self._output, self._split, self._formats, self._attrs, task.shard, self._items(task))
        self._written.inc()
        self._bytes_written.inc(sum(f["bytes"] for f in summary["files"]))
        yield compact_summary(summary)

    def _items(self, task: ShardTask) -> Iterator:
        """The shard's EncodedSamples and dead-letter entries, in input order, one at a time."""
        from kraken.womd.records import resolve_format

        duplicates = {(d.file_index, d.record): d for d in task.duplicates}
        failed_copies = {(c.file_index, c.record): c for c in task.failed_copies}
        for part in task.parts:
            errors: list[RecordError] = []
            file_format = resolve_format(self._input_format, part.path)
            auto = self._input_format == "auto"
            for rec in read_part(part, errors):
                self._records.inc()
                self._bytes_read.inc(len(rec.data))
                decode_stats: dict = {}
                duplicate = duplicates.get((rec.file_index, rec.record))
                if duplicate is not None:  # the planner saw its id earlier in the input
                    self._failed.inc()
                    Metrics.counter(METRICS_NAMESPACE, "errors_duplicate").inc()
                    yield duplicate.dead_letter()
                    continue
                try:
                    sample = featurize_record(rec, self._config, self._split, file_format, auto, decode_stats)
                except Exception as err:  # noqa: BLE001 - see the class docstring
                    if not isinstance(err, RecordError):
                        err = RecordError(
                            "unexpected",
                            f"{type(err).__name__}: {err} (not anticipated by the decoder or "
                            "featurizer: please report it with this record)",
                            path=rec.source,
                            record=rec.record,
                        )
                    if decode_stats.get("slow_messages"):
                        self._slow.inc()
                    self._failed.inc()
                    Metrics.counter(METRICS_NAMESPACE, f"errors_{err.kind}").inc()
                    entry = decode_dead_letter(err, rec)
                    copy = failed_copies.get((rec.file_index, rec.record))
                    if copy is not None:  # another copy of its id is kept (pipelines.duplicates)
                        entry["kept_copy"] = {"source": copy.kept_path, "record": copy.kept_record}
                    yield entry
                    continue
                self._ok.inc()
                if decode_stats["slow_messages"]:
                    self._slow.inc()
                self._agents.update(sum(sample.stats["agents_by_type"].values()))
                yield sample
            for err in errors:
                Metrics.counter(METRICS_NAMESPACE, f"errors_{err.kind}").inc()
                yield dead_letter(err, "read")


class BuildShards(beam.PTransform):
    """ShardTask -> one summary dict per shard (written now or found complete)."""

    def __init__(
        self, output: str, split: str, formats: tuple[str, ...], attrs: dict, config, input_format: str = "auto"
    ):
        super().__init__()
        self._fn = BuildShardFn(output, split, formats, attrs, config, input_format)

    def expand(self, tasks):
        return tasks | "ReadDecodeFeaturizeWrite" >> beam.ParDo(self._fn)
