"""Shard files: write each shard once, atomically, reproducibly (pipelines/build.py calls it).

Files of shard `{split}-{shard:06d}` under OUTPUT/shards/ (the layout and its byte rules are
kraken.format's: format/manifest.py names the files, format/tar.py writes the tar,
format/zarr_store.py the store, format/digest.py the digests):
    NAME.tar            WebDataset tar (--formats wds)
    NAME.zarr/          Zarr v2 store (--formats zarr)
    NAME.summary.json   the shard's summary: scenes, every file with its size and sha256,
                        statistics accumulator, dead letters. Written last: it is the commit
                        marker. A shard is complete exactly when its summary exists.

Samples are written as they are featurized, to every format at once; a shard is never held
in memory. Every file is first built in a staging folder (a hidden `.staging/` beside the
shards for local output, so the final step is an atomic rename; a local temporary folder for
remote output, uploaded object by object, GCS objects appearing whole) and only then given its
final name. A killed run can leave staging folders (removed by the next run) and, for Zarr on
object stores, a partly uploaded store without a summary: neither looks complete, and the
shard is rewritten.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import shutil
import tempfile
import uuid
from typing import Iterable, Iterator

import apache_beam as beam
from apache_beam.io.filesystem import BeamIOError, CompressionTypes
from apache_beam.io.filesystems import FileSystems

from kraken.format.digest import sha256_file, tree_files
from kraken.format.manifest import (FORMAT_SUFFIXES, SHARDS_DIR, SUMMARY_SUFFIX, compact_summary, dead_letter_sort_key,
                                    encode_json, shard_name)
from kraken.format.tar import TarShardWriter
from pipelines.featurize import EncodedSample
from pipelines.stats import empty_stats, error_stats, merge_stats

__all__ = [
    "FORMATS",
    "write_shard",
    "summary_path",
    "check_formats",
    "ReadShardSummaries",
    "complete_shards",
    "shards_dir",
    "write_text",
    "read_text",
    "remove_staging",
]

FORMATS = tuple(FORMAT_SUFFIXES)  # ("wds", "zarr"), the canonical order
STAGING = ".staging"


def _is_local(path: str) -> bool:
    return "://" not in path


def shards_dir(output: str) -> str:
    return FileSystems.join(output, SHARDS_DIR)


def write_text(path: str, text: str | Iterable[str]) -> None:
    """Writes a text file atomically: temporary name, then rename (objects appear whole).
    `text` may be an iterable of pieces, written as they come (a large dead-letter file)."""
    pieces = [text] if isinstance(text, str) else text
    if _is_local(path):
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        tmp = f"{os.path.dirname(path) or '.'}/.{os.path.basename(path)}.tmp-{uuid.uuid4().hex}"
        try:
            with open(tmp, "wb") as f:
                for piece in pieces:
                    f.write(piece.encode())
            os.replace(tmp, path)
        except OSError as err:
            if os.path.exists(tmp):
                os.remove(tmp)
            raise OSError(err.errno, f"cannot write {path}: {err.strerror or err}") from None
        return
    with FileSystems.create(path, mime_type="application/json", compression_type=CompressionTypes.UNCOMPRESSED) as f:
        for piece in pieces:
            f.write(piece.encode())


def read_text(path: str) -> str:
    if _is_local(path):
        with open(path, "rb") as f:
            return f.read().decode()
    with FileSystems.open(path, compression_type=CompressionTypes.UNCOMPRESSED) as f:
        return f.read().decode()


def _tree_entries(root: str) -> list[dict]:
    """Every file under a local folder: path (relative to the shards dir), bytes, sha256; sorted."""
    return [{"path": rel, "bytes": os.path.getsize(full), "sha256": sha256_file(full)} for rel, full in tree_files(root)]


def _publish(staged: str, dest: str) -> None:
    """Moves a staged file or folder to its final place (atomic rename when local)."""
    if _is_local(dest):
        if os.path.isdir(dest):
            shutil.rmtree(dest)  # a store from a killed run (no summary): not complete
        os.replace(staged, dest)
        return
    if os.path.isdir(staged):
        for dirpath, _, filenames in os.walk(staged):
            for name in sorted(filenames):
                full = os.path.join(dirpath, name)
                rel = os.path.relpath(full, staged).replace(os.sep, "/")
                _upload(full, f"{dest}/{rel}")
    else:
        _upload(staged, dest)


def _upload(local: str, dest: str) -> None:
    with open(local, "rb") as src, FileSystems.create(dest, compression_type=CompressionTypes.UNCOMPRESSED) as out:
        shutil.copyfileobj(src, out, 1 << 22)


def summary_path(output: str, split: str, shard: int) -> str:
    """Where a shard's summary (its commit marker) lives."""
    return FileSystems.join(shards_dir(output), shard_name(split, shard) + SUMMARY_SUFFIX)


def check_formats(formats) -> tuple[str, ...]:
    """The formats in their canonical order; refuses unknown or no formats."""
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown or not formats:
        raise ValueError(f"formats should be a non-empty subset of {FORMATS}, got {tuple(formats)}")
    return tuple(f for f in FORMATS if f in formats)


def write_shard(output: str, split: str, formats: tuple[str, ...], attrs: dict, shard: int,
                items: Iterable[EncodedSample | dict], expected: int) -> dict:
    """Writes one shard's files from its items as they come, then its summary (the commit
    marker); returns the summary.

    Args:
      items: the shard's EncodedSamples and dead-letter entries, in input order; consumed once,
        each sample written to every format before the next is drawn (one in memory at a time).
      expected: the number of records in the shard (the Zarr arrays are made that large once,
        and cut to the samples that came).

    Samples keep their input order, so the bytes depend only on the input; dead letters are
    sorted by (source, record).
    """
    formats = check_formats(formats)
    name = shard_name(split, shard)
    directory = shards_dir(output)
    keys: list[str] = []
    sources: dict[str, tuple[str, int]] = {}
    published: list[str] = []
    dead: list[dict] = []
    stats = empty_stats()
    if _is_local(directory):
        staging_root = os.path.join(directory, STAGING)
        os.makedirs(staging_root, exist_ok=True)
        staging = tempfile.mkdtemp(prefix=f"{name}-", dir=staging_root)
    else:
        staging = tempfile.mkdtemp(prefix=f"kraken-{name}-")
    try:
        tar = TarShardWriter(os.path.join(staging, name + ".tar")) if "wds" in formats else None

        def samples() -> Iterator:
            for item in items:
                if not isinstance(item, EncodedSample):
                    dead.append(item)
                    merge_stats(stats, error_stats(item["kind"]))
                    continue
                if item.key in sources:  # a safety net: the planner settles every id two records claim
                    entry = _duplicate_in_shard(item, sources[item.key])
                    dead.append(entry)
                    merge_stats(stats, error_stats(entry["kind"]))
                    continue
                sources[item.key] = (_source(item), item.record)
                keys.append(item.key)
                merge_stats(stats, item.stats)
                if tar is not None:
                    tar.write(item.key, item.members)
                yield item.members  # the Zarr store keeps the same bundles (contract v3)

        try:
            pending = samples()
            first = next(pending, None) if "zarr" in formats else None
            if first is not None:  # a store needs at least one sample
                from kraken.format.zarr_store import write_zarr_shard

                write_zarr_shard(os.path.join(staging, name + ".zarr"), itertools.chain([first], pending),
                                 {**attrs, "shard": name}, num_samples=expected)
            for _ in pending:  # the tar alone, or what the store left (nothing)
                pass
        finally:
            if tar is not None:
                tar.close()
        files = _staged_files(name, staging) if keys else []  # every record failed: the summary alone
        for entry_name in sorted({f["path"].split("/")[0] for f in files}):
            dest = FileSystems.join(directory, entry_name)
            published.append(dest)  # before the move: a move that fails half way is taken back too
            _publish(os.path.join(staging, entry_name), dest)
        summary = {
            "shard": shard,
            "name": name,
            "scenes": len(keys),
            "keys": keys,
            "files": files,
            "stats": stats,
            "dead_letter": sorted(dead, key=dead_letter_sort_key),
        }
        write_text(summary_path(output, split, shard), encode_json(summary))
    except OSError as err:
        # A full or read-only output: take back what this shard published, so that nothing
        # carries its final name without the summary that commits it; the rerun writes it again.
        for dest in published:
            _unpublish(dest)
        raise OSError(err.errno, f"cannot write shard {name} to {directory}: {err.strerror or err}"
                      f" (at {err.filename or staging})") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return summary


def _unpublish(dest: str) -> None:
    """Best effort: removes a published shard file or store (local output only)."""
    if _is_local(dest):
        if os.path.isdir(dest):
            shutil.rmtree(dest, ignore_errors=True)
        elif os.path.exists(dest):
            with contextlib.suppress(OSError):
                os.remove(dest)


def _source(item: EncodedSample) -> str:
    meta = getattr(item.sample, "meta", None) or {}
    return meta.get("source") or f"input file {item.file_index}"


def _duplicate_in_shard(item: EncodedSample, kept: tuple[str, int]) -> dict:
    source = _source(item)
    return {
        "source": source, "record": item.record, "scenario_id": item.key, "kind": "duplicate",
        "field": "scenario_id", "stage": "write",
        "message": f"{source}: record {item.record}: scenario {item.key}: field scenario_id: this scenario id "
                   f"is already in the shard, from {kept[0]} record {kept[1]}; that copy is kept [duplicate]",
        "identical": None,  # the encoded samples are compared, not the records' bytes
        "kept_copy": {"source": kept[0], "record": kept[1]},
    }


def _staged_files(name: str, staging: str) -> list[dict]:
    files: list[dict] = []
    tar = os.path.join(staging, name + ".tar")
    if os.path.exists(tar):
        files.append({"path": name + ".tar", "bytes": os.path.getsize(tar), "sha256": sha256_file(tar)})
    store = os.path.join(staging, name + ".zarr")
    if os.path.isdir(store):
        files.extend(_tree_entries(store))
    return files


class ReadShardSummaries(beam.PTransform):
    """The (compacted) summaries of shards completed by an earlier run (paths listed at construction)."""

    def __init__(self, paths: list[str]):
        super().__init__()
        self._paths = sorted(paths)

    def expand(self, pbegin):
        return (
            pbegin
            | "ListCompleteShards" >> beam.Create(self._paths)
            | "LoadShardSummary" >> beam.Map(lambda path: compact_summary(json.loads(read_text(path))))
        )


def complete_shards(output: str, split: str) -> dict[int, str]:
    """Shard number -> summary path, for every shard of `split` already complete in OUTPUT."""
    pattern = FileSystems.join(shards_dir(output), f"{split}-*{SUMMARY_SUFFIX}")
    try:
        found = FileSystems.match([pattern])[0].metadata_list
    except BeamIOError:  # the folder does not exist (yet)
        return {}
    out = {}
    prefix = f"{split}-"
    for meta in found:
        base = meta.path.rstrip("/").rsplit("/", 1)[-1]
        number = base[len(prefix): -len(SUMMARY_SUFFIX)]
        if number.isdigit() and len(number) == 6:
            out[int(number)] = meta.path
    return out


def remove_staging(output: str) -> None:
    """Removes staging folders a killed run left behind (local output only)."""
    directory = shards_dir(output)
    if _is_local(directory):
        shutil.rmtree(os.path.join(directory, STAGING), ignore_errors=True)
