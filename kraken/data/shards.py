"""Shard lists (manifest, paths, brace patterns, URLs) and reading one tar shard, checked whole.

The manifest, the tar and its member names are read by kraken.format (manifest.py, tar.py),
as by every other reader; this module adds URLs and the checks a training run needs.

Where shards come from:
    shards_from_manifest("out/manifest.json")        the pipeline's manifest (pipelines/manifest.py):
                                                      shard names, scene counts, files under
                                                      OUTPUT/<files.shards>
    expand_shards("data/training-{000000..000041}.tar")  brace pattern (webdataset's expansion)
    expand_shards(["a.tar", "gs://bucket/b.tar", "pipe:gsutil cat gs://bucket/c.tar"])

Opening a URL (`open_url`): a local path or `file:` URL with open(); `pipe:`, `http(s):` and
webdataset's other schemes with `webdataset.gopen`; any other `scheme://` (gs, s3, az, ...)
through fsspec, which needs the scheme's package (gcsfs, s3fs, ...).
"""

from __future__ import annotations

import dataclasses
import io
import os
import posixpath
import re

from kraken.data.errors import PICKLE_SUFFIXES
from kraken.errors import FormatError, ShardError
from kraken.format import CONTRACT_VERSION, MEMBER_SUFFIXES, decode_meta
from kraken.format.manifest import FORMAT_SUFFIXES, MANIFEST, decode_manifest, shard_paths
from kraken.format.members import required_members
from kraken.format.tar import TruncatedTar, read_tar, split_member_name
from kraken.paths import is_remote

__all__ = ["Shard", "expand_shards", "shards_from_manifest", "open_url", "read_tar_shard", "RawSample"]

_WDS_SCHEMES = ("pipe:", "http://", "https://", "ais://", "sftp://", "ftps://", "scp://", "htgs://")


@dataclasses.dataclass(frozen=True)
class Shard:
    """One shard: where it is, and how many scenes the manifest says it holds (None: unknown)."""

    url: str
    scenes: int | None = None


# A sample as read from a tar: {"__key__": str, "__url__": str, suffix: bytes, ...}; only the
# contract's member suffixes are kept.
RawSample = dict


def expand_shards(shards) -> list[Shard]:
    """Shards from a brace pattern, a list of paths / URLs / Shards, or a manifest path.

    Args:
      shards: a string (brace-expanded, "::" separates several patterns; a path ending in
        manifest.json is read as a manifest), or a list of strings or Shards.

    Raises:
      ValueError: no shards.
    """
    import webdataset as wds

    if isinstance(shards, str):
        if shards.endswith("manifest.json"):
            return shards_from_manifest(shards)
        out = [Shard(u) for u in wds.shardlists.expand_urls(shards)]
    else:
        out = [s if isinstance(s, Shard) else Shard(str(s)) for s in shards]
    if not out:
        raise ValueError(f"shards should name at least one shard, got {shards!r}")
    return out


def _read_text(url: str) -> str:
    if is_remote(url) and not url.startswith("file:"):
        import fsspec

        with fsspec.open(url, "rt") as f:
            return f.read()
    with open(re.sub(r"^file://?", "/", url) if url.startswith("file:") else url) as f:
        return f.read()


def shards_from_manifest(path: str, fmt: str = "wds") -> list[Shard]:
    """The shards a pipeline run lists in its manifest.json (pipelines/manifest.py, version 1).

    Args:
      path: the manifest.json, or the run's OUTPUT folder; local or a URL (fsspec).
      fmt: "wds" for the .tar files, "zarr" for the .zarr stores.

    Raises:
      ValueError: not a manifest this reader knows, or fmt unknown.
    """
    if fmt not in FORMAT_SUFFIXES:
        raise ValueError(f"fmt should be 'wds' or 'zarr', got {fmt!r}")
    if not path.endswith(".json"):
        path = posixpath.join(path, MANIFEST) if is_remote(path) else os.path.join(path, MANIFEST)
    try:
        text = _read_text(path)
    except OSError as err:
        raise FormatError(f"{path}: cannot read the manifest ({err})") from None
    manifest = decode_manifest(text, path)
    contract = manifest.get("contract_version")
    if contract != CONTRACT_VERSION:
        raise FormatError(f"{path}: shards of contract version {contract!r}; this reader knows {CONTRACT_VERSION}")
    base = path.rsplit("/", 1)[0] if "/" in path else "."
    out = [Shard(f"{base}/{rel}", scenes) for rel, scenes in shard_paths(manifest, fmt)]
    if not out:
        raise FormatError(
            f"{path}: the manifest lists no {FORMAT_SUFFIXES[fmt]} shards (formats written: see its config)"
        )
    return out


def open_url(url: str):
    """A binary file object for a shard: local path, `file:`, webdataset schemes, or fsspec.

    Raises:
      ShardError: kind "missing" when the shard does not exist or cannot be opened.
    """
    try:
        if url.startswith(_WDS_SCHEMES):
            import webdataset as wds

            return wds.gopen(url, "rb")
        if is_remote(url) and not url.startswith("file:"):
            import fsspec

            return fsspec.open(url, "rb").open()
        return open(re.sub(r"^file://?", "/", url) if url.startswith("file:") else url, "rb")
    except FileNotFoundError as err:
        raise ShardError(url, "missing", f"no such shard ({err.strerror or err})") from None
    except OSError as err:
        raise ShardError(url, "missing", f"cannot open the shard ({err})") from None


def read_tar_shard(url: str, expected: int | None = None) -> list[RawSample]:
    """Reads a whole tar shard and checks it before any of its samples is used.

    Checks: the tar reads to its end; no member has a pickle suffix (PICKLE_SUFFIXES); every key
    has the members its meta.contents calls for (kraken.format.members.required_members); each
    meta.json is JSON of the known contract version; the sample count matches the manifest when `expected` is given (a tar cut at a
    member boundary reads as a shorter, valid tar). A shard is ~256 samples of ~30 KB, so
    holding it whole costs a few MB and lets a bad shard be refused as one unit. Members with
    other suffixes are dropped unread.

    Returns:
      The samples in tar order: {"__key__", "__url__", "meta.json", "agents.ktb", and "raster.ktb"
      and / or "map.ktb"}.

    Raises:
      ShardError: naming the shard and what is wrong with it.
    """
    stream = open_url(url)
    samples: dict[str, RawSample] = {}
    try:
        for name, body in read_tar(stream.read(), url):
            key, suffix = split_member_name(name)
            if key is None:
                continue
            last = suffix.rsplit(".", 1)[-1].lower()
            if last in PICKLE_SUFFIXES:
                raise ShardError(
                    url,
                    "pickle",
                    f"member {name} is a pickle ({last}); kraken never "
                    "unpickles shard data, and a shard holding one was not written by the kraken "
                    "pipeline: refusing the whole shard",
                    key=key,
                )
            sample = samples.setdefault(key, {"__key__": key, "__url__": url})
            if suffix in sample:
                raise ShardError(url, "unreadable", f"member {name} appears twice", key=key)
            if suffix in MEMBER_SUFFIXES:
                sample[suffix] = body
    except ShardError:
        raise
    except FormatError as err:  # the reader names the url; ShardError names it too
        kind = "truncated" if isinstance(err, TruncatedTar) else "unreadable"
        raise ShardError(url, kind, str(err).removeprefix(f"{url}: ")) from None
    except OSError as err:
        raise ShardError(url, "unreadable", f"cannot read the tar ({err}); re-copy or regenerate this shard") from None
    finally:
        if isinstance(stream, io.IOBase) or hasattr(stream, "close"):
            stream.close()
    out = list(samples.values())
    for sample in out:
        if "meta.json" not in sample:
            raise ShardError(
                url,
                "incomplete",
                "lacks member(s) meta.json (a truncated or partly written shard)",
                key=sample["__key__"],
            )
        try:
            meta = decode_meta(sample["meta.json"], f"{sample['__key__']}.meta.json")
        except FormatError as err:
            raise ShardError(url, "unreadable", str(err), key=sample["__key__"]) from None
        if meta.get("contract_version") != CONTRACT_VERSION:
            raise ShardError(
                url,
                "version",
                f"contract version {meta.get('contract_version')!r} is not supported "
                f"(this reader knows version {CONTRACT_VERSION}); upgrade kraken or re-run the "
                "pipeline",
                key=sample["__key__"],
            )
        missing = [s for s in required_members(meta) if s not in sample]
        if missing:
            raise ShardError(
                url,
                "incomplete",
                f"lacks member(s) {', '.join(missing)} (a truncated or partly written shard)",
                key=sample["__key__"],
            )
    if expected is not None and len(out) != expected:
        raise ShardError(
            url,
            "truncated" if len(out) < expected else "incomplete",
            f"holds {len(out)} samples, the manifest says {expected}",
        )
    if not out:
        raise ShardError(url, "unreadable", "holds no samples")
    return out
