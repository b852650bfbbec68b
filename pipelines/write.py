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
in memory. Every file is first built in a local staging folder (a hidden `.staging/` beside
the shards for local output, a temporary folder for an object store) and only then given its
final name: locally by an atomic rename; on an object store by uploading each object under
`shards/.staging/NAME-<random>/` and then copying it to its final name on the server (objects
appear whole; no bytes travel twice), so an upload that fails half way leaves nothing under a
final name. The summary follows. A killed run can leave staging folders or objects and, on an
object store, the final objects of the shard it was committing without their summary: the
next run removes both before it starts (`remove_staging`), and rewrites that shard.

Object stores: `s3://` goes through one boto3 client per process, configured from the
pipeline's S3Options (`--s3_endpoint_url`, `--s3_access_key_id`, ..., else boto3's own
environment and files); every other scheme (`gs://`, ...) through Beam's FileSystems. Why not
Beam's S3 filesystem for writes: it builds a new client for every call (0.3 s each, measured on
the development machine, against 0.02 s a request on one client) and uploads every object as a
multipart upload, which cannot create an empty object (a run without dead letters writes an
empty dead_letter.jsonl). Inputs are still matched and read through Beam's filesystems. A
failing request becomes an OSError naming the object's URL.
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import json
import os
import shutil
import tempfile
import threading
import uuid
from collections.abc import Iterable, Iterator

import apache_beam as beam
from apache_beam.io.filesystem import BeamIOError, CompressionTypes
from apache_beam.io.filesystems import FileSystems

from kraken.format.digest import sha256_file
from kraken.format.manifest import (
    FORMAT_SUFFIXES,
    SHARDS_DIR,
    SUMMARY_SUFFIX,
    compact_summary,
    dead_letter_sort_key,
    encode_json,
    fold_store_files,
    shard_name,
)
from kraken.format.tar import TarShardWriter
from kraken.paths import is_remote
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
    "uncommitted_objects",
    "exists",
    "list_objects",
    "delete_objects",
    "s3_client",
]

FORMATS = tuple(FORMAT_SUFFIXES)  # ("wds", "zarr"), the canonical order
STAGING = ".staging"


def _is_s3(path: str) -> bool:
    return path.startswith("s3://")


def _split_s3(url: str) -> tuple[str, str]:
    bucket, _, key = url[len("s3://") :].partition("/")
    return bucket, key


_S3_LOCK = threading.Lock()
_S3_CLIENTS: dict = {}
_S3_FIELDS = (
    "s3_access_key_id",
    "s3_secret_access_key",
    "s3_session_token",
    "s3_endpoint_url",
    "s3_region_name",
    "s3_api_version",
    "s3_verify",
    "s3_disable_ssl",
)


def s3_client():
    """The process's boto3 S3 client, configured as Beam's S3 filesystem would be (S3Options).

    The options are the ones Beam's filesystems use: those given to FileSystems.set_options (the
    launcher sets them before it touches OUTPUT; a worker's SDK harness sets them from the job's
    options). One client per process and set of options; boto3 clients are thread-safe.
    """
    from apache_beam.io.aws.clients.s3 import boto3_client
    from apache_beam.options.pipeline_options import PipelineOptions, S3Options
    from apache_beam.options.value_provider import RuntimeValueProvider

    # Where Beam's FileSystems.get_filesystem looks for them (no public accessor).
    options = FileSystems._pipeline_options or RuntimeValueProvider.runtime_options or {}  # noqa: SLF001
    if isinstance(options, PipelineOptions):
        view = options.view_as(S3Options)
        settings = tuple(getattr(view, f) for f in _S3_FIELDS)
    else:
        settings = tuple(options.get(f) for f in _S3_FIELDS)
    key = (os.getpid(), settings)
    with _S3_LOCK:
        client = _S3_CLIENTS.get(key)
        if client is None:
            client = _S3_CLIENTS[key] = boto3_client.Client(options).client
    return client


def _store_error(err: Exception, what: str, url: str) -> OSError:
    """An object store's failure as an OSError naming the object (ENOENT for a missing one)."""
    response = getattr(err, "response", None) or {}
    code = str(response.get("Error", {}).get("Code", ""))
    status = response.get("ResponseMetadata", {}).get("HTTPStatusCode")
    missing = code in ("404", "NoSuchKey", "NotFound", "NoSuchBucket") or status == 404
    if isinstance(err, OSError) and err.errno is not None and not response:
        number = err.errno
    else:
        number = errno.ENOENT if missing else errno.EIO
    reason = (err.strerror if isinstance(err, OSError) and err.strerror else str(err)).strip() or type(err).__name__
    return OSError(number, f"cannot {what} {url}: {reason}")


def _s3_call(what: str, url: str, call, *args, **kwargs):
    from botocore.exceptions import BotoCoreError, ClientError

    try:
        return call(*args, **kwargs)
    except (BotoCoreError, ClientError, OSError) as err:
        raise _store_error(err, what, url) from None


def _put_file(local: str, url: str) -> None:
    """Uploads one local file to an object URL (the object appears whole)."""
    if _is_s3(url):
        bucket, key = _split_s3(url)
        _s3_call("upload to", url, s3_client().upload_file, local, bucket, key)
        return
    try:
        with open(local, "rb") as src, FileSystems.create(url, compression_type=CompressionTypes.UNCOMPRESSED) as out:
            shutil.copyfileobj(src, out, 1 << 22)
    except Exception as err:  # noqa: BLE001 - every filesystem's own errors, named and re-raised as OSError
        raise _store_error(err, "upload to", url) from None


def list_objects(prefix: str, limit: int | None = None, shallow: bool = False) -> dict[str, int]:
    """URL -> size of every object whose URL starts with `prefix` (an object-store URL), at most
    `limit` of them; {} for none.

    Args:
      shallow: only the objects with no "/" after the prefix's last one (on S3, a listing with a
        delimiter: a shard's summary and tar, not the objects of every Zarr store).

    Raises:
      OSError: the store cannot be listed (naming the prefix).
    """
    if _is_s3(prefix):
        bucket, key = _split_s3(prefix)
        out = {}
        pages = (
            s3_client()
            .get_paginator("list_objects_v2")
            .paginate(
                Bucket=bucket,
                Prefix=key,
                **({"Delimiter": "/"} if shallow else {}),
                PaginationConfig={"MaxItems": limit} if limit else {},
            )
        )
        for page in _s3_call("list", prefix, list, pages):
            for obj in page.get("Contents", ()):
                out[f"s3://{bucket}/{obj['Key']}"] = obj["Size"]
        return out
    try:
        found = FileSystems.match([prefix + "**"], limits=[limit] if limit else None)[0].metadata_list
    except BeamIOError as err:
        if any(
            isinstance(e, FileNotFoundError) or "nonexistent" in str(e) or "404" in str(e)
            for e in (err.exception_details or {}).values()
        ):
            return {}
        raise _store_error(err, "list", prefix) from None
    folder = prefix.rsplit("/", 1)[0] + "/"
    return {m.path: m.size_in_bytes for m in found if not shallow or "/" not in m.path[len(folder) :]}


def delete_objects(urls: Iterable[str]) -> None:
    """Deletes objects (of one store); missing ones are no error."""
    urls = sorted(urls)
    if not urls:
        return
    if _is_s3(urls[0]):
        by_bucket: dict[str, list[str]] = {}
        for url in urls:
            bucket, key = _split_s3(url)
            by_bucket.setdefault(bucket, []).append(key)
        for bucket, keys in by_bucket.items():
            for i in range(0, len(keys), 1000):  # the most one request takes
                batch = [{"Key": k} for k in keys[i : i + 1000]]
                where = f"s3://{bucket}/{keys[i]}"
                done = _s3_call(
                    "delete", where, s3_client().delete_objects, Bucket=bucket, Delete={"Objects": batch, "Quiet": True}
                )
                failed = done.get("Errors") or []
                if failed:
                    first = failed[0]
                    raise OSError(
                        errno.EIO,
                        f"cannot delete s3://{bucket}/{first.get('Key')}: {first.get('Code')} {first.get('Message')}",
                        f"s3://{bucket}/{first.get('Key')}",
                    )
        return
    try:
        FileSystems.delete(urls)
    except BeamIOError as err:
        real = {p: e for p, e in (err.exception_details or {}).items() if not isinstance(e, FileNotFoundError)}
        if real:
            path, cause = next(iter(real.items()))
            raise _store_error(cause, "delete", path) from None


def _copy_objects(pairs: list[tuple[str, str]]) -> None:
    """Server-side copies (source URL, destination URL), in order."""
    for src, dest in pairs:
        if _is_s3(src):
            bucket, key = _split_s3(src)
            dest_bucket, dest_key = _split_s3(dest)
            # The managed copy: one CopyObject request, or a multipart copy above 5 GiB.
            _s3_call("copy to", dest, s3_client().copy, {"Bucket": bucket, "Key": key}, dest_bucket, dest_key)
        else:
            try:
                FileSystems.copy([src], [dest])
            except Exception as err:  # noqa: BLE001 - named and re-raised as OSError
                raise _store_error(err, "copy to", dest) from None


def exists(url: str) -> bool:
    """Whether a file or object exists (an OSError naming it when the store cannot say)."""
    if not is_remote(url):
        return os.path.exists(url)
    if _is_s3(url):
        from botocore.exceptions import ClientError

        bucket, key = _split_s3(url)
        try:
            s3_client().head_object(Bucket=bucket, Key=key)
        except ClientError as err:
            if _store_error(err, "read", url).errno == errno.ENOENT:
                return False
            raise _store_error(err, "read", url) from None
        except Exception as err:  # noqa: BLE001 - botocore's connection errors
            raise _store_error(err, "read", url) from None
        return True
    try:
        return FileSystems.exists(url)
    except BeamIOError as err:
        raise _store_error(err, "read", url) from None


def shards_dir(output: str) -> str:
    return FileSystems.join(output, SHARDS_DIR)


def write_text(path: str, text: str | Iterable[str]) -> None:
    """Writes a text file atomically: temporary name, then rename (objects appear whole).
    `text` may be an iterable of pieces, written as they come (a large dead-letter file)."""
    pieces = [text] if isinstance(text, str) else text
    if not is_remote(path):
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
    if _is_s3(path):
        bucket, key = _split_s3(path)
        if isinstance(text, str):
            _s3_call(
                "write",
                path,
                s3_client().put_object,
                Bucket=bucket,
                Key=key,
                Body=text.encode(),
                ContentType="application/json",
            )
            return
        # A large dead-letter file: spooled to disk past 8 MiB, then one managed upload.
        with tempfile.SpooledTemporaryFile(max_size=8 << 20) as buf:
            for piece in pieces:
                buf.write(piece.encode())
            buf.seek(0)
            _s3_call(
                "write",
                path,
                s3_client().upload_fileobj,
                buf,
                bucket,
                key,
                ExtraArgs={"ContentType": "application/json"},
            )
        return
    try:
        with FileSystems.create(
            path, mime_type="application/json", compression_type=CompressionTypes.UNCOMPRESSED
        ) as f:
            for piece in pieces:
                f.write(piece.encode())
    except Exception as err:  # noqa: BLE001 - every filesystem's own errors, named and re-raised as OSError
        raise _store_error(err, "write", path) from None


def read_text(path: str) -> str:
    """A whole text file or object (an OSError naming it when it cannot be read)."""
    if not is_remote(path):
        with open(path, "rb") as f:
            return f.read().decode()
    if _is_s3(path):
        bucket, key = _split_s3(path)
        body = _s3_call("read", path, s3_client().get_object, Bucket=bucket, Key=key)["Body"]
        return _s3_call("read", path, body.read).decode()
    try:
        with FileSystems.open(path, compression_type=CompressionTypes.UNCOMPRESSED) as f:
            return f.read().decode()
    except Exception as err:  # noqa: BLE001 - every filesystem's own errors, named and re-raised as OSError
        raise _store_error(err, "read", path) from None


def _publish(staged: str, dest: str) -> None:
    """Moves a staged local file or folder to its final local place (an atomic rename)."""
    if os.path.isdir(dest):
        shutil.rmtree(dest)  # a store from a killed run (no summary): not complete
    os.replace(staged, dest)


def _staged_objects(staging: str, files: list[dict]) -> list[tuple[str, str]]:
    """(local path, path relative to the shards folder) of every staged file, in manifest order."""
    return [(os.path.join(staging, *f["path"].split("/")), f["path"]) for f in files]


def _publish_remote(staging: str, files: list[dict], directory: str, name: str, published: list[str]) -> None:
    """Uploads a shard's staged files under a staging prefix, then copies them to their final
    names on the server; `published` gets each final URL before its copy (to be taken back on
    failure). The staged objects are deleted afterwards."""
    prefix = f"{directory}/{STAGING}/{name}-{uuid.uuid4().hex[:12]}"
    pairs = []
    try:
        for local, rel in _staged_objects(staging, files):
            _put_file(local, f"{prefix}/{rel}")
            pairs.append((f"{prefix}/{rel}", f"{directory}/{rel}"))
        for src, dest in pairs:
            published.append(dest)
            _copy_objects([(src, dest)])
    finally:
        with contextlib.suppress(OSError):
            delete_objects(src for src, _ in pairs)


def summary_path(output: str, split: str, shard: int) -> str:
    """Where a shard's summary (its commit marker) lives."""
    return FileSystems.join(shards_dir(output), shard_name(split, shard) + SUMMARY_SUFFIX)


def check_formats(formats) -> tuple[str, ...]:
    """The formats in their canonical order; refuses unknown or no formats."""
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown or not formats:
        raise ValueError(f"formats should be a non-empty subset of {FORMATS}, got {tuple(formats)}")
    return tuple(f for f in FORMATS if f in formats)


def write_shard(
    output: str, split: str, formats: tuple[str, ...], attrs: dict, shard: int, items: Iterable[EncodedSample | dict]
) -> dict:
    """Writes one shard's files from its items as they come, then its summary (the commit
    marker); returns the summary.

    Args:
      items: the shard's EncodedSamples and dead-letter entries, in input order; consumed once,
        each sample written to the tar before the next is drawn (the Zarr store keeps the
        shard's arrays until its end: they are padded to its largest sample).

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
    if not is_remote(directory):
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
                yield item.sample  # the Zarr store: the same values (a featurized sample decodes to its own bits)

        store_files: list[dict] = []
        try:
            pending = samples()
            first = next(pending, None) if "zarr" in formats else None
            if first is not None:  # a store needs at least one sample
                from kraken.format.zarr_store import write_zarr_shard

                store_files = write_zarr_shard(
                    os.path.join(staging, name + ".zarr"), itertools.chain([first], pending), {**attrs, "shard": name}
                )
            for _ in pending:  # the tar alone, or what the store left (nothing)
                pass
        finally:
            if tar is not None:
                tar.close()
        files = _staged_files(name, staging, store_files) if keys else []  # every record failed: the summary alone
        if not is_remote(directory):
            for entry_name in sorted({f["path"].split("/")[0] for f in files}):
                dest = os.path.join(directory, entry_name)
                published.append(dest)  # before the move: a move that fails half way is taken back too
                _publish(os.path.join(staging, entry_name), dest)
        else:
            _publish_remote(staging, files, directory, name, published)
        summary = {
            "shard": shard,
            "name": name,
            "scenes": len(keys),
            "keys": keys,
            "files": fold_store_files(files),  # the store's ~40 files a sample as one entry
            "stats": stats,
            "dead_letter": sorted(dead, key=dead_letter_sort_key),
        }
        write_text(summary_path(output, split, shard), encode_json(summary))
    except OSError as err:
        # A full or read-only output: take back what this shard published, so that nothing
        # carries its final name without the summary that commits it; the rerun writes it again.
        # (On an object store that is down, taking back fails too: the next run removes them.)
        _unpublish(published)
        at = f" (at {err.filename or staging})" if not is_remote(directory) else ""  # a URL names its object
        raise OSError(err.errno, f"cannot write shard {name} to {directory}: {err.strerror or err}{at}") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return summary


def _unpublish(published: list[str]) -> None:
    """Best effort: removes published shard files, stores or objects."""
    local = [p for p in published if not is_remote(p)]
    for dest in local:
        if os.path.isdir(dest):
            shutil.rmtree(dest, ignore_errors=True)
        elif os.path.exists(dest):
            with contextlib.suppress(OSError):
                os.remove(dest)
    with contextlib.suppress(OSError):
        delete_objects(p for p in published if is_remote(p))


def _source(item: EncodedSample) -> str:
    meta = getattr(item.sample, "meta", None) or {}
    return meta.get("source") or f"input file {item.file_index}"


def _duplicate_in_shard(item: EncodedSample, kept: tuple[str, int]) -> dict:
    source = _source(item)
    return {
        "source": source,
        "record": item.record,
        "scenario_id": item.key,
        "kind": "duplicate",
        "field": "scenario_id",
        "stage": "write",
        "message": f"{source}: record {item.record}: scenario {item.key}: field scenario_id: this scenario id "
        f"is already in the shard, from {kept[0]} record {kept[1]}; that copy is kept [duplicate]",
        "identical": None,  # the encoded samples are compared, not the records' bytes
        "kept_copy": {"source": kept[0], "record": kept[1]},
    }


def _staged_files(name: str, staging: str, store_files: list[dict]) -> list[dict]:
    """The summary's file entries: the tar's, then the store's as its writer listed them."""
    files: list[dict] = []
    tar = os.path.join(staging, name + ".tar")
    if os.path.exists(tar):
        files.append({"path": name + ".tar", "bytes": os.path.getsize(tar), "sha256": sha256_file(tar)})
    return files + store_files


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
    """Shard number -> summary path, for every shard of `split` already complete in OUTPUT.

    Raises:
      OSError: the object store cannot be listed (naming it).
    """
    directory = shards_dir(output)
    if not is_remote(directory):
        pattern = FileSystems.join(directory, f"{split}-*{SUMMARY_SUFFIX}")
        try:
            paths = [m.path for m in FileSystems.match([pattern])[0].metadata_list]
        except BeamIOError:  # the folder does not exist (yet)
            return {}
    else:
        paths = [u for u in list_objects(f"{directory}/{split}-", shallow=True) if u.endswith(SUMMARY_SUFFIX)]
    out = {}
    prefix = f"{split}-"
    for path in paths:
        base = path.rstrip("/").rsplit("/", 1)[-1]
        number = base[len(prefix) : -len(SUMMARY_SUFFIX)]
        if number.isdigit() and len(number) == 6:
            out[int(number)] = path
    return out


def uncommitted_objects(output: str) -> list[str]:
    """The objects under OUTPUT/shards/ that a run must not leave (object stores): everything
    under the staging prefix, and every final-named object of a shard without a summary."""
    directory = shards_dir(output)
    found = list_objects(f"{directory}/")
    names = {url[len(directory) + 1 :] for url in found}
    committed = {n[: -len(SUMMARY_SUFFIX)] for n in names if n.endswith(SUMMARY_SUFFIX) and "/" not in n}
    out = []
    for rel in sorted(names):
        top = rel.split("/", 1)[0]
        if top == STAGING or top.split(".", 1)[0] not in committed:
            out.append(f"{directory}/{rel}")
    return out


def remove_staging(output: str) -> None:
    """Removes what a killed run left behind: staging folders (local output); on an object
    store, the staging prefix and the final-named objects of shards without a summary.

    Raises:
      OSError: the object store cannot be listed or written (naming the object).
    """
    directory = shards_dir(output)
    if not is_remote(directory):
        shutil.rmtree(os.path.join(directory, STAGING), ignore_errors=True)
        return
    delete_objects(uncommitted_objects(output))
